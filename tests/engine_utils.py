"""Helpers of the engine tests: infos made once per session by `create_data` on the tiny dataset, CLI subprocesses,
killing a training run mid-way, and small models with awkward gradients (with config files that subprocesses load)."""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import pickle
import signal
import subprocess
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Dict, Iterator, List, Mapping, Optional

import torch
from ddeval_plugins.baselines.planners import EgoMLP
from forked_cli import CliProcess, finish, run_cli
from torch import nn

from ddeval.engine.features import cache_features
from ddeval.interfaces import PlanOutput

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EGO_MLP = os.path.join(ROOT, "configs", "baselines", "ego_mlp.py")
CONST_VEL = os.path.join(ROOT, "configs", "baselines", "constant_velocity.py")
GT_ORACLE = os.path.join(ROOT, "configs", "baselines", "gt_oracle.py")
_CACHE: Dict[str, str] = {}


def engine_infos(tiny_root: str, tmp_path_factory) -> str:
    """INFOS_DIR with train.pkl / val.pkl from `create_data` (tiny: 1 scene of 10 samples each), plus
    both.pkl (train + val: 2 scenes), both6.pkl (the first 6 keyframes of each: enough for a full motion queue of 4
    frames to roll once) and train_valid.pkl (train with every ego-future mask set to 1); made once
    per run (shared by xdist workers, see conftest.shared_folder)."""
    if tiny_root in _CACHE:
        return _CACHE[tiny_root]
    from conftest import shared_folder

    def make(folder) -> None:
        from ddeval.data.convert import create_data

        out = str(folder / "infos")
        create_data(tiny_root, "v1.0-mini", out, workers=1, progress=False)
        data = {s: _read(os.path.join(out, f"{s}.pkl")) for s in ("train", "val")}
        _write(os.path.join(out, "both.pkl"), data["train"]["infos"] + data["val"]["infos"], data["train"])
        _write(os.path.join(out, "both6.pkl"), data["train"]["infos"][:6] + data["val"]["infos"][:6], data["train"])
        valid = [dict(i, gt_ego_fut_masks=[1.0] * 6) for i in data["train"]["infos"]]
        _write(os.path.join(out, "train_valid.pkl"), valid, data["train"])

    name = "engine-" + hashlib.md5(tiny_root.encode()).hexdigest()[:8]  # one per dataroot
    _CACHE[tiny_root] = str(shared_folder(tmp_path_factory, name, make) / "infos")
    return _CACHE[tiny_root]


def _read(path: str) -> dict:
    with open(path, "rb") as f:
        return pickle.load(f)


def _write(path: str, infos: List[dict], like: dict) -> None:
    with open(path, "wb") as f:
        pickle.dump({"infos": infos, "metadata": like.get("metadata", {})}, f)


def env(**extra: str) -> Dict[str, str]:
    """The subprocess environment: one torch thread (fast and reproducible on a shared 2-core machine)."""
    e = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    e.update(extra)
    return e


def run_ranks(args: List[str], nproc: int = 2, timeout: float = 240, check: bool = True) -> subprocess.CompletedProcess:
    """`ddeval ARGS` as ``nproc`` processes of one run (forked, `forked_cli.finish`), each with the environment
    torchrun gives its workers: RANK, LOCAL_RANK, WORLD_SIZE, MASTER_ADDR/PORT and TORCHELASTIC_USE_AGENT_STORE, the
    rendezvous store being hosted outside the workers (here by this process, as torchrun's agent hosts it), but
    without torchrun's launcher process; torchrun itself runs in test_tools' `dist_train.sh` test. Until 2026-12-24
    rank 0 hosted the store; in 2 of 9 suite runs that day a 2-rank training whose log had reached its end did not
    exit before the timeout, for a cause not found. None has hung since the store moved here (9 suite runs and 36
    more 2-rank runs that day); one that times out shows each rank's stacks (`finish`)."""
    from torch.distributed import TCPStore

    store = TCPStore("127.0.0.1", 0, nproc, is_master=True, wait_for_workers=False)  # lives until the run ends
    return finish([CliProcess(args, env(RANK=str(r), LOCAL_RANK=str(r), WORLD_SIZE=str(nproc),
                                        LOCAL_WORLD_SIZE=str(nproc), MASTER_ADDR="127.0.0.1",
                                        MASTER_PORT=str(store.port), TORCHELASTIC_USE_AGENT_STORE="True"))
                   for r in range(nproc)], timeout, check)


def run(args: List[str], timeout: float = 180, check: bool = True) -> subprocess.CompletedProcess:
    """`ddeval ARGS` in a process of its own (forked, `forked_cli`), with the tests' subprocess environment."""
    return run_cli(args, env(), timeout=timeout, check=check)


def final_weights(work_dir: str, iteration: Optional[int] = None) -> Dict[str, torch.Tensor]:
    from ddeval.engine.checkpoint import WorkDir

    wd = WorkDir(work_dir)
    path = wd.checkpoint(iteration) if iteration is not None else wd.latest()
    return torch.load(path, map_location="cpu", weights_only=True)["model"]


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run in-process training with ``n`` torch threads, restoring the previous count afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def cache_splits(exp: Any, checkpoint: str, out: str) -> str:
    """`ddeval cache-features` of `exp`'s train and val splits from `checkpoint` into `out` (CPU, one thread)."""
    with torch_threads(1):
        for split in ("train", "val"):
            cache_features(exp, checkpoint, split, out, device="cpu", progress=False)
    return out


def last_logged_iter(wd: str) -> int:
    """The largest iteration in the last complete lines of a work dir's log.jsonl (-1: none yet)."""
    try:
        with open(os.path.join(wd, "log.jsonl"), "rb") as f:
            f.seek(max(0, os.path.getsize(f.name) - 4096))
            lines = f.read().decode("utf-8", "replace").splitlines()
        return max((json.loads(line).get("iter", -1) for line in lines[1:-1] if line.startswith("{")), default=-1)
    except (OSError, ValueError):
        return -1


def kill_mid_run(args: List[str], wd: str, at_least: int, beside: Optional[Callable[[], Any]] = None) -> int:
    """Start `ddeval ARGS` (forked, `forked_cli`) and SIGKILL it once its log shows iteration >= at_least; returns
    the last logged iteration. ``beside`` (the uninterrupted reference run, in this process) runs meanwhile, while a
    thread watches the log; each run is one thread, so on 2 cores they overlap without changing each other's
    numbers."""
    proc = CliProcess(args, env())
    watcher = threading.Thread(target=_kill_at, args=(proc, wd, at_least), daemon=True)
    watcher.start()
    try:
        if beside is not None:
            beside()
    finally:
        watcher.join(timeout=180)
        proc.wait(timeout=60)
    err = proc.output()[1]
    assert proc.returncode == -signal.SIGKILL, f"run ended before the kill: {proc.returncode}\n{err[-3000:]}"
    return last_logged_iter(wd)


def _kill_at(proc: CliProcess, wd: str, at_least: int) -> None:
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if last_logged_iter(wd) >= at_least:
            proc.send_signal(signal.SIGKILL)
            return
        time.sleep(0.005)


class BranchSkipMLP(EgoMLP):
    """A small ego MLP with a second head `extra` that only even-numbered calls (2, 4, ...) use: on the odd ones
    `extra` takes no part in the loss, so its gradient is None on every process alike."""

    def __init__(self) -> None:
        super().__init__(hidden=16, layers=2, use_history=False)
        self.extra = nn.Linear(13, 12)
        self.calls = 0

    def plan(self, batch: Mapping[str, Any]) -> PlanOutput:
        self.calls += 1
        plan = super().plan(batch).plan
        if self.calls % 2 == 0:
            plan = plan + 0.1 * self.extra(self._features(batch)).view(-1, 6, 2)
        return PlanOutput(plan)


@dataclass(frozen=True)
class BranchSkipConfig:
    def build(self) -> BranchSkipMLP:
        return BranchSkipMLP()


class RankNaNMLP(EgoMLP):
    """A small ego MLP whose loss is nan on the chosen calls (counted from 1) on one rank only."""

    def __init__(self, bad: tuple, rank: int) -> None:
        super().__init__(hidden=16, layers=2, use_history=False)
        self.bad, self.rank, self.calls = set(bad), rank, 0

    def loss(self, batch: Mapping[str, Any]) -> Dict[str, torch.Tensor]:
        self.calls += 1
        out = super().loss(batch)
        rank = torch.distributed.get_rank() if torch.distributed.is_initialized() else 0
        if self.calls in self.bad and rank == self.rank:
            out["loss_plan_l1"] = out["loss_plan_l1"] * float("nan")
        return out


@dataclass(frozen=True)
class RankNaNConfig:
    bad: tuple = ()
    rank: int = 0

    def build(self) -> RankNaNMLP:
        return RankNaNMLP(self.bad, self.rank)


def model_config_file(folder: str, infos_dir: str, model: str, **train: Any) -> str:
    """A config file in ``folder`` whose model is the expression ``model`` over this module's names (e.g.
    ``"BranchSkipConfig()"``), on the ``train_valid`` split of ``infos_dir`` with a global batch of 4."""
    settings = {"iterations": 6, "lr": 1e-2, "weight_decay": 0.1, "warmup_iters": 0, "grad_clip": 10.0,
                "log_interval": 1, "checkpoint_interval": 1, "base_batch_size": 4, **train}
    path = os.path.join(folder, "model_config.py")
    with open(path, "w") as f:
        f.write(f"import sys\nsys.path.insert(0, {os.path.dirname(os.path.abspath(__file__))!r})\n"
                "from ddeval.experiment import DataConfig, Experiment, TrainConfig\n"
                "from engine_utils import *  # noqa: F401,F403\n"
                f"config = Experiment(name='engine_test_model', model={model},\n"
                f"    data=DataConfig(infos_dir={infos_dir!r}, train_split='train_valid', batch_size=4),\n"
                f"    train=TrainConfig(**{settings!r}))\n")
    return path
