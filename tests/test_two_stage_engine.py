"""The engine on the reduced stage-2 model (`test_two_stage.SMALL + HEAD`, from scratch): exact resume after
SIGKILL (weights, optimizer, RNG and the temporal state: the instance queue and both instance banks travel in the
checkpoint), and `ddeval test` under 2 processes writes what 1 process writes, motion rows included."""
from __future__ import annotations

import json
import os
from typing import Any, Dict, List, Sequence

import pytest
import torch
from engine_utils import ddeval_cmd, finish, kill_mid_run, run, start
from test_two_stage import FROZEN, HEAD, SMALL, STAGE2

from ddeval.engine import checkpoint as ck
from ddeval.engine.train_log import read_jsonl

TOTAL = 6  # sequences are 5 frames long: iteration 6 starts new sequences (queue and banks reset for them)
QUEUE = "motion_plan_head.instance_queue._extra_state"
BANKS = ("det_head.instance_bank._extra_state", "map_head.instance_bank._extra_state")


def _sets(items: Sequence[str]) -> List[str]:
    return [a for item in items for a in ("--set", item)]


def _train(infos: str, wd: str, *more: str) -> List[str]:
    """`ddeval train` of the reduced stage-2 model (dropout, GridMask and augmentation on), checkpoints every 2."""
    return ddeval_cmd("train", STAGE2, "--work-dir", wd, "--device", "cpu",
                      *_sets(SMALL + HEAD + FROZEN + [f"data.infos_dir={infos}", f"train.iterations={TOTAL}",
                                             "train.checkpoint_interval=2", "model.init_from=none"]), *more)


class Reference:
    """The uninterrupted run, started in the background (it overlaps the run a test kills); `wd()` waits for it."""

    def __init__(self, cmd: List[str], wd: str):
        self.proc, self.path, self.done = start(cmd), wd, False

    def wd(self) -> str:
        if not self.done:
            finish(self.proc)
            self.done = True
        return self.path


@pytest.fixture(scope="module")
def reference(infos, tmp_path_factory) -> Reference:
    wd = str(tmp_path_factory.mktemp("stage2_engine") / "ref")
    return Reference(_train(infos, wd), wd)


def _curve(wd: str) -> List[tuple]:
    return [(r["iter"], r["loss"]) for r in read_jsonl(os.path.join(wd, "log.jsonl"), "train")]


def _equal(a: Any, b: Any) -> bool:
    """Bit-identical nested state: tensors by `torch.equal` (dtype and shape included), containers elementwise."""
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    return a == b


def _load(wd: str) -> Dict[str, Any]:
    return torch.load(ck.WorkDir(wd).latest(), map_location="cpu", weights_only=True)


def test_stage2_resume_after_sigkill_is_bit_identical(infos, reference, tmp_path):
    """Killed after the checkpoint of iteration 4 (queue full: 4 frames), resumed: the final weights, optimizer
    state, instance queue and instance banks, and the logged losses equal the uninterrupted run's bit for bit."""
    cut = str(tmp_path / "cut")
    killed_at = kill_mid_run(_train(infos, cut), cut, at_least=5)
    saved = _load(cut)
    assert saved["iteration"] == 4 and 5 <= killed_at < TOTAL
    queue = saved["model"][QUEUE]
    assert len(queue["feature_queue"]) == 4 and queue["feature_queue"][0].shape == (2, 24, 32)
    assert int(queue["ego_period"].min()) == 4 and saved["model"][BANKS[0]]["cached_feature"].shape == (2, 12, 32)
    run(_train(infos, cut, "--resume"), timeout=300)
    a, b = _load(reference.wd()), _load(cut)
    assert a["iteration"] == b["iteration"] == TOTAL
    tensors = [k for k in a["model"] if isinstance(a["model"][k], torch.Tensor)]
    assert len(tensors) > 300 and all(_equal(a["model"][k], b["model"][k]) for k in tensors)
    assert _equal(a["optimizer"], b["optimizer"]) and len(a["optimizer"]["state"]) > 200
    for k in (QUEUE, *BANKS):
        assert _equal(a["model"][k], b["model"][k]), k
    assert a["model"][QUEUE]["ego_period"].tolist() == [[1], [1]]  # iteration 6 started new sequences
    assert _curve(cut) == _curve(reference.wd()) and len(_curve(reference.wd())) == TOTAL


def test_stage2_test_two_processes_write_what_one_writes(infos, reference, tmp_path):
    """Both tiny scenes (`both` split): each of the 2 processes runs one whole scene with its queue and banks; the
    results (plans, candidates, detection, map and motion rows) equal the 1-process file's exactly."""

    def test(out: str, nproc: int) -> Dict[str, Any]:
        args = ["test", STAGE2, "--data", infos, "--checkpoint", reference.wd(), "--split", "both", "--out", out,
                "--device", "cpu", *_sets(SMALL + HEAD + FROZEN + ["model.init_from=none"])]
        run(ddeval_cmd(*args, nproc=nproc), timeout=400)
        with open(out) as f:
            return json.load(f)

    p1, p2 = test(str(tmp_path / "one.json"), 1), test(str(tmp_path / "two.json"), 2)
    assert p1["meta"]["world_size"] == 1 and p2["meta"]["world_size"] == 2
    assert p1["meta"]["num_samples"] == p2["meta"]["num_samples"] == 20
    rows = [r["motion"]["trajectories"] for r in p1["results"].values()]
    assert sum(len(m) for m in rows) > 0 and all(len(m) == len(r["detection"]) for m, r in
                                                 zip(rows, p1["results"].values()))
    assert p1["results"] == p2["results"]
