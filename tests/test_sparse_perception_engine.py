"""The engine on the stage-1 model (a reduced tiny config): exact resume after SIGKILL (the instance bank's temporal
cache travels in the checkpoint), 2 processes == 1 process in training, and `ddeval test` under 2 processes writes
what 1 process writes."""
from __future__ import annotations

import json
import os

import pytest
import torch
from engine_utils import ROOT, ddeval_cmd, final_weights, finish, kill_mid_run, run, start

from ddeval.engine import checkpoint as ck
from ddeval.engine.train_log import read_jsonl

TINY = os.path.join(ROOT, "configs", "tiny_stage1.py")
#: A smaller stage-1 model for fast engine checks.
SMALL = ["model.embed_dims=32", "model.det_encoder_dims=(16,4,4,8)", "model.num_det_anchors=24",
         "model.num_det_temp_instances=12", "model.det_num_output=24", "model.num_map_anchors=6",
         "data.input_size=(176,64)", "data.batch_size=2",
         "model.frozen_stages=3"]  # backward skips the stem and layer1-3 (about 35 % less CPU); layer4 trains
#: No per-process randomness and no batch statistics, so that W processes compute what one process computes.
DETERMINISTIC_MATH = ["model.dropout=0.0", "model.attn_drop=0.0", "model.grid_mask_prob=0.0", "model.norm_eval=True"]


def _sets(*groups):
    return [a for group in groups for item in group for a in ("--set", item)]


def _train(infos, wd, iterations, extra=(), more=(), nproc=1):
    return ddeval_cmd("train", TINY, "--work-dir", wd, "--device", "cpu",
                      *_sets(SMALL, [f"data.infos_dir={infos}", f"train.iterations={iterations}",
                                     "train.checkpoint_interval=2", "train.log_interval=1", "train.warmup_iters=2",
                                     "train.deterministic=True"], extra), *more, nproc=nproc)


def _curve(wd):
    return [(r["iter"], r["loss"]) for r in read_jsonl(os.path.join(wd, "log.jsonl"), "train")]


def test_stage1_resume_after_sigkill_is_bit_identical(infos, tmp_path):
    """GridMask, dropout, augmentation and the temporal instance bank all on: the resumed run ends bit-identical."""
    total = 8
    ref, cut = str(tmp_path / "ref"), str(tmp_path / "cut")
    reference = start(_train(infos, ref, total))  # runs beside the killed one
    killed_at = kill_mid_run(_train(infos, cut, total), cut, at_least=5)
    saved = torch.load(ck.WorkDir(cut).latest(), weights_only=True)
    assert saved["iteration"] <= killed_at < total
    bank = saved["model"]["det_head.instance_bank._extra_state"]
    assert bank["cached_feature"] is not None and bank["cached_feature"].shape == (2, 12, 32)
    run(_train(infos, cut, total, more=["--resume"]), timeout=300)
    finish(reference)
    a, b = final_weights(ref), final_weights(cut)
    tensors = [k for k in a if isinstance(a[k], torch.Tensor)]
    assert len(tensors) > 100 and all(torch.equal(a[k], b[k]) for k in tensors)
    for k in ("det_head.instance_bank._extra_state",):
        assert torch.equal(a[k]["cached_anchor"], b[k]["cached_anchor"])
    assert _curve(cut) == _curve(ref)


def test_stage1_two_processes_match_one_process(infos, tmp_path):
    one, two = str(tmp_path / "one"), str(tmp_path / "two")
    run(_train(infos, one, 4, DETERMINISTIC_MATH), timeout=300)
    run(_train(infos, two, 4, DETERMINISTIC_MATH, nproc=2), timeout=400)
    c1, c2 = _curve(one), _curve(two)
    assert [i for i, _ in c1] == [i for i, _ in c2] == [1, 2, 3, 4]
    assert [v for _, v in c2] == pytest.approx([v for _, v in c1], rel=1e-5)
    a, b = final_weights(one), final_weights(two)
    tensors = [k for k in a if isinstance(a[k], torch.Tensor) and a[k].is_floating_point()]
    # float summation order differs; Adam turns a tiny gradient difference into at most ~lr-sized steps (lr 1e-3)
    assert max(float((a[k] - b[k]).abs().max()) for k in tensors) < 1e-4


def test_stage1_test_two_processes_write_what_one_writes(infos, tmp_path):
    """Both tiny scenes (`both` split), so each of the 2 processes runs one whole scene with its temporal bank."""
    wd = str(tmp_path / "w")
    run(_train(infos, wd, 2), timeout=300)

    def test(out, nproc):
        args = ["test", TINY, "--data", infos, "--checkpoint", wd, "--split", "both", "--out", out, "--device", "cpu",
                *_sets(SMALL)]
        run(ddeval_cmd(*args, nproc=nproc), timeout=400)
        with open(out) as f:
            return json.load(f)

    p1, p2 = test(str(tmp_path / "one.json"), 1), test(str(tmp_path / "two.json"), 2)
    assert p2["meta"]["world_size"] == 2 and p1["meta"]["num_samples"] == p2["meta"]["num_samples"] == 20
    assert p1["results"] == p2["results"]
