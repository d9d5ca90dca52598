"""The engine on the reduced stage-2 model (`test_two_stage.SMALL + HEAD`, from scratch): `ddeval test` under 2
processes writes what 1 process writes, motion rows included (each process runs one whole scene with its queue and
banks). This is also the 2-process inference test of stage 1 (the model holds stage 1's heads and banks). The
exact resume of this model family is `test_diffusion_engine.py`'s (DiffusionDrive: the same heads,
queue and banks, plus the diffusion noise); its helpers (`_equal`, `_load`, `_curve`) live here."""
from __future__ import annotations

import json
import os
from typing import Any, Dict, List, Sequence

import torch
from engine_utils import run_ranks, torch_threads
from test_two_stage import FROZEN, HEAD, SMALL, STAGE2

from ddeval.config import load_config
from ddeval.engine import checkpoint as ck
from ddeval.engine.test import run_test
from ddeval.engine.train import train
from ddeval.engine.train_log import read_jsonl

TOTAL = 6  # sequences are 5 frames long: iteration 6 starts new sequences (queue and banks reset for them)
QUEUE = "motion_plan_head.instance_queue._extra_state"
BANKS = ("det_head.instance_bank._extra_state", "map_head.instance_bank._extra_state")


def _sets(items: Sequence[str]) -> List[str]:
    return [a for item in items for a in ("--set", item)]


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


def test_stage2_test_two_processes_write_what_one_writes(infos, tmp_path):
    """Both tiny scenes, their first 6 keyframes (`both6` split: the motion queue of 4 frames fills and rolls once):
    each of the 2 processes runs one whole scene with its queue and banks; the results (plans, candidates, detection,
    map and motion rows) equal the 1-process file's exactly. The weights
    come from a 1-iteration run (any trained weights prove it); the 1-process side runs in this process."""
    sets = SMALL + HEAD + FROZEN + [f"data.infos_dir={infos}", "model.init_from=none"]
    wd, one, two = str(tmp_path / "w"), str(tmp_path / "one.json"), str(tmp_path / "two.json")
    with torch_threads(1):
        train(load_config(STAGE2, sets + ["train.iterations=1"]), wd, device="cpu", progress=False)
        run_test(load_config(STAGE2, sets), one, checkpoint=wd, split="both6", device="cpu", progress=False)
    run_ranks(["test", STAGE2, "--data", infos, "--checkpoint", wd, "--split", "both6", "--out", two,
               "--device", "cpu", *_sets(sets)], timeout=400)
    p1, p2 = (json.load(open(path)) for path in (one, two))
    assert p1["meta"]["world_size"] == 1 and p2["meta"]["world_size"] == 2
    assert p1["meta"]["num_samples"] == p2["meta"]["num_samples"] == 12
    rows = [r["motion"]["trajectories"] for r in p1["results"].values()]
    assert sum(len(m) for m in rows) > 0 and all(len(m) == len(r["detection"]) for m, r in
                                                 zip(rows, p1["results"].values()))
    assert p1["results"] == p2["results"]
