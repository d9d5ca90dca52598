"""Stage 2 under torchrun: 2 gloo processes train the reduced stage-2 model as 1 process does (no dropout, no
GridMask, BatchNorm in eval mode, including the motion head's ego encoder; Hungarian ties broken alike, see
`rounded_assign`); and the stage-2 configs carry the reference recipe (spec/model.md §2.8) on top of their stage-1
configs."""
from __future__ import annotations

import dataclasses
import os
from typing import Tuple

import numpy as np
import pytest
import torch
from engine_utils import ROOT, engine_infos, final_weights, run_ranks, torch_threads
from scipy.optimize import linear_sum_assignment

from ddeval.config import load_config
from ddeval.engine.train import train
from ddeval.engine.train_log import read_jsonl
from ddeval_plugins.sparse_perception import targets
from ddeval_plugins.sparse_perception.configs import SparsePerceptionConfig
from test_two_stage import FROZEN, HEAD, SMALL, STAGE2

DETERMINISTIC_MATH = ["model.dropout=0.0", "model.attn_drop=0.0", "model.grid_mask_prob=0.0", "model.norm_eval=True"]
TESTS = os.path.dirname(os.path.abspath(__file__))


def rounded_assign(cost: torch.Tensor) -> Tuple[np.ndarray, np.ndarray]:
    """`targets._assign` on the (P, G) cost rounded to 0.01: an exact tie of the L1 matching cost (two GTs of one
    class beyond two predictions in every costed dimension) is then broken by the solver alike in every process,
    not by the float rounding of the cost entries (which differs between 1 x batch 2 and 2 x batch 1)."""
    c = cost.detach().cpu().double().numpy()
    c = np.where(np.isnan(c) | np.isneginf(c), 1e8, c)
    return linear_sum_assignment(np.round(c, 2))


def _tie_break_config(folder: str) -> str:
    """A config file: the stage-2 config, with `rounded_assign` as the Hungarian assignment of the process."""
    path = os.path.join(folder, "stage2_tie_break.py")
    with open(path, "w") as f:
        f.write(f"import runpy\nimport sys\nsys.path.insert(0, {TESTS!r})\n"
                "from ddeval_plugins.sparse_perception import targets\n"
                "from test_two_stage_dist import rounded_assign\n"
                "targets._assign = rounded_assign\n"
                f"config = runpy.run_path({STAGE2!r})['config']\n")
    return path


def _records(wd):
    return read_jsonl(os.path.join(wd, "log.jsonl"), "train")


def test_l1_matching_has_exact_ties_that_rounding_breaks():
    """Predictions at x = 1 and 2, GTs (same class) at x = 5 and 9, everything else equal: both assignments cost
    exactly the same (the L1 box term is 2 * 0.25 * (4 + 7) = 2 * 0.25 * (8 + 3)), so noise of 1e-6 on one entry
    picks the assignment; the motion targets (one future per GT) differ between the two. `rounded_assign` keeps
    one answer."""
    box = torch.zeros(2, 10, dtype=torch.float64)
    box[:, 7] = 1.0  # cos yaw
    box[:, 0] = torch.tensor([1.0, 2.0])
    gt = torch.zeros(2, 9, dtype=torch.float64)
    gt[:, 3:6] = 1.0
    gt[:, 0] = torch.tensor([5.0, 9.0])
    target = targets.encode_box_target(gt)[:, :10]
    labels, logits = torch.tensor([8, 8]), torch.zeros(2, 10, dtype=torch.float64)
    sampler = targets.BoxTarget()
    cost = sampler.cost(logits, box, labels, target, sampler.instance_weights(labels, target))
    assert float(cost[0, 0] + cost[1, 1]) == float(cost[0, 1] + cost[1, 0])
    noise = torch.tensor([[1e-6, 0.0], [0.0, 0.0]], dtype=torch.float64)
    assert targets._assign(cost + noise)[1].tolist() == [1, 0] and targets._assign(cost - noise)[1].tolist() == [0, 1]
    assert rounded_assign(cost + noise)[1].tolist() == rounded_assign(cost - noise)[1].tolist()


def test_stage2_two_processes_match_one_process(tiny_root, tmp_path_factory, tmp_path, monkeypatch):
    """Every logged loss agrees to 1e-5 relative on every iteration, and the weights to 1e-5, with Hungarian ties
    broken alike (`rounded_assign`). Without it, iteration 3's motion losses differ by ~1e-3 relative: two exact
    ties of the det matching (a pedestrian pair in each sample) are broken one way in 1 process and the other in 2,
    which swaps the pairs' motion targets (docs/stage2.md)."""
    infos = engine_infos(tiny_root, tmp_path_factory)
    # AdamW's first steps are ~lr in size whatever the gradient's magnitude, so a float-rounding difference in a
    # near-zero gradient becomes an lr-sized weight difference: a small lr keeps that below the tolerance; one
    # checkpoint (the final weights) per run, as nothing reads the others (a 0.9 s save each)
    sets = SMALL + HEAD + FROZEN + DETERMINISTIC_MATH + [f"data.infos_dir={infos}", "train.iterations=3",
                                                "model.init_from=none", "train.lr=1e-5", "train.checkpoint_interval=3"]
    one, two = str(tmp_path / "one"), str(tmp_path / "two")
    monkeypatch.setattr(targets, "_assign", rounded_assign)
    with torch_threads(1):
        train(load_config(STAGE2, sets), one, device="cpu", progress=False)
    run_ranks(["train", _tie_break_config(str(tmp_path)), "--work-dir", two, "--device", "cpu",
               *[a for s in sets for a in ("--set", s)]], timeout=400)
    r1, r2 = _records(one), _records(two)
    assert [r["iter"] for r in r1] == [r["iter"] for r in r2] == [1, 2, 3]
    names = sorted(k for k in r1[0] if k.startswith("loss_"))
    assert len(names) == 18 and any(k.startswith("loss_motion_") for k in names)
    for a, b in zip(r1, r2):
        for k in names:
            assert b[k] == pytest.approx(a[k], rel=1e-5, abs=1e-6), (a["iter"], k)
    a, b = final_weights(one), final_weights(two)
    floats = [k for k in a if isinstance(a[k], torch.Tensor) and a[k].is_floating_point()]
    assert any(k.startswith("motion_plan_head.") for k in floats)
    assert max(float((a[k] - b[k]).abs().max()) for k in floats) < 1e-5


def _perception(cfg):
    return {f.name: getattr(cfg, f.name) for f in dataclasses.fields(SparsePerceptionConfig)
            if f.name != "num_map_temp_instances"}


def test_stage2_configs_carry_the_reference_recipe():
    s1 = load_config(os.path.join(ROOT, "configs", "sparsedrive_small_stage1.py"))
    s2 = load_config(os.path.join(ROOT, "configs", "sparsedrive_small_stage2.py"))
    assert (s2.train.lr, s2.train.backbone_lr_mult, s2.data.batch_size, s2.train.base_batch_size,
            s2.train.iterations) == (3e-4, 0.1, 48, 48, 5860)
    assert (s2.train.warmup_iters, s2.train.min_lr_ratio, s2.train.grad_clip, s2.train.amp) == (500, 1e-3, 25.0, True)
    assert s2.model.num_map_temp_instances == 33 and s2.model.init_from == "work/stage1"
    assert (s2.model.motion_anchors, s2.model.plan_anchors) == ("data/kmeans/kmeans_motion_6.npz",
                                                                "data/kmeans/kmeans_plan_6.npz")
    assert _perception(s2.model) == _perception(s1.model)
    t1 = load_config(os.path.join(ROOT, "configs", "tiny_stage1_mini.py"))
    t2 = load_config(os.path.join(ROOT, "configs", "tiny_stage2_sparsedrive.py"))
    assert _perception(t2.model) == _perception(t1.model) and t2.model.init_from == "work/s1"
    assert (t2.train.lr, t2.train.backbone_lr_mult, t2.data) == (1e-3, 0.1, t1.data)
    assert t1.data.train_split == "train" and t1.data.test_split == "val"
