"""Helpers of the engine tests: infos made once per session by `create_data` on the tiny dataset, CLI subprocesses,
killing a training run mid-way."""
from __future__ import annotations

import contextlib
import json
import os
import pickle
import signal
import subprocess
import sys
import time
from typing import Dict, Iterator, List, Optional

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EGO_MLP = os.path.join(ROOT, "configs", "baselines", "ego_mlp.py")
CONST_VEL = os.path.join(ROOT, "configs", "baselines", "constant_velocity.py")
GT_ORACLE = os.path.join(ROOT, "configs", "baselines", "gt_oracle.py")
_CACHE: Dict[str, str] = {}


def engine_infos(tiny_root: str, tmp_path_factory) -> str:
    """INFOS_DIR with train.pkl / val.pkl from `create_data` (tiny: 1 scene of 10 samples each), plus
    both.pkl (train + val: 2 scenes) and train_valid.pkl (train with every ego-future mask set to 1)."""
    if tiny_root in _CACHE:
        return _CACHE[tiny_root]
    from ddeval.data.convert import create_data

    out = str(tmp_path_factory.mktemp("engine") / "infos")
    create_data(tiny_root, "v1.0-mini", out, workers=1, progress=False)
    data = {s: _read(os.path.join(out, f"{s}.pkl")) for s in ("train", "val")}
    _write(os.path.join(out, "both.pkl"), data["train"]["infos"] + data["val"]["infos"], data["train"])
    valid = [dict(i, gt_ego_fut_masks=[1.0] * 6) for i in data["train"]["infos"]]
    _write(os.path.join(out, "train_valid.pkl"), valid, data["train"])
    _CACHE[tiny_root] = out
    return out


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


def ddeval_cmd(*args: str, nproc: int = 1) -> List[str]:
    """`python -m ddeval ...`, or the same under `torch.distributed.run --nproc_per_node nproc`."""
    if nproc == 1:
        return [sys.executable, "-m", "ddeval", "--quiet", *args]
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
            "-m", "ddeval", "--quiet", *args]


def run(cmd: List[str], timeout: float = 180, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, cwd=ROOT, env=env(), capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} -> {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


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


def last_logged_iter(wd: str) -> int:
    """The largest iteration in the last complete lines of a work dir's log.jsonl (-1: none yet)."""
    try:
        with open(os.path.join(wd, "log.jsonl"), "rb") as f:
            f.seek(max(0, os.path.getsize(f.name) - 4096))
            lines = f.read().decode("utf-8", "replace").splitlines()
        return max((json.loads(line).get("iter", -1) for line in lines[1:-1] if line.startswith("{")), default=-1)
    except (OSError, ValueError):
        return -1


def kill_mid_run(cmd: List[str], wd: str, at_least: int) -> int:
    """Start `cmd` and SIGKILL it once its log shows iteration >= at_least; returns the last logged iteration."""
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    try:
        while time.time() < deadline and proc.poll() is None:
            if last_logged_iter(wd) >= at_least:
                proc.send_signal(signal.SIGKILL)
                break
            time.sleep(0.005)
    finally:
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, f"run ended before the kill: {proc.returncode}"
    return last_logged_iter(wd)
