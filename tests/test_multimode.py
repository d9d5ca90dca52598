"""Multi-mode metrics: DiffusionDrive's mode diversity D (Eq. 1) and min-over-K L2 by hand, the protocol-L2-only path
against the full planning evaluation, and `ddeval score`'s multimode block on the tiny synthetic dataset."""
from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
import shapely

from ddeval.cli import main
from ddeval.data.convert import create_data
from ddeval.data.gt_cache import load_gt_cache
from ddeval.errors import InputError
from ddeval.eval.predictions import make_meta, write_predictions
from ddeval.metrics.diversity import mode_diversity, trajectory_areas
from ddeval.metrics.planning import PROTOCOLS, evaluate_l2, evaluate_planning

R = 0.925  # half ego width
DISC = 16 * math.sin(math.pi / 16) * R ** 2  # shapely's round caps: a 32-gon inscribed in the circle (quad_segs 8)


def _straight(sign: float, step: float = 1.0) -> np.ndarray:
    """(6, 2) straight ahead (sign +1) or backwards (-1), `step` m per waypoint."""
    return np.stack([np.zeros(6), sign * step * np.arange(1, 7)], -1)


def test_diversity_by_hand():
    ahead, back = _straight(1), _straight(-1)
    # one mode, identical modes, a standing ego (all modes one disc): no diversity
    assert mode_diversity(ahead[None, None])[0] == 0.0
    assert mode_diversity(np.stack([ahead] * 4)[None])[0] == 0.0
    assert mode_diversity(np.zeros((1, 3, 6, 2)))[0] == 0.0
    # ahead and back, 6 m each: capsules of 2 R L + disc, union 2 R (2 L) + disc
    single, union = 2 * R * 6 + DISC, 2 * R * 12 + DISC
    want = 1 - single / union
    assert mode_diversity(np.stack([ahead, back])[None])[0] == pytest.approx(want, abs=1e-9)
    # three modes: ahead 6 m, back 6 m, back 3 m (inside the second): mean of (single, single, 2 R 3 + disc) / union
    short = _straight(-1, 0.5)
    third = 2 * R * 3 + DISC
    want3 = 1 - (2 * single + third) / 3 / union
    d = mode_diversity(np.stack([np.stack([ahead, back, short]), np.stack([ahead, back, back])]))
    assert d == pytest.approx([want3, want], abs=1e-9)


def test_diversity_is_eq1_as_written():
    """Area(tau_i ∩ U) / Area(tau_i ∪ U) computed literally equals the simplified form used."""
    rng = np.random.default_rng(3)
    cands = rng.normal(0, 1.5, (4, 5, 6, 2)).cumsum(2)
    polys = trajectory_areas(cands)
    lit = []
    for row in polys:
        u = shapely.union_all(row)
        lit.append(1 - np.mean([shapely.intersection(p, u).area / shapely.union(p, u).area for p in row]))
    assert mode_diversity(cands) == pytest.approx(lit, abs=1e-9)
    with pytest.raises(InputError, match=r"at least one mode \(K >= 1\)"):
        mode_diversity(np.zeros((2, 0, 6, 2)))
    with pytest.raises(InputError, match="finite waypoints"):
        mode_diversity(np.full((1, 2, 6, 2), np.nan))


def test_protocol_l2_alone_equals_the_full_evaluation():
    rng = np.random.default_rng(0)
    gt = rng.normal(0, 1, (10, 6, 2)).cumsum(1)
    mask = np.ones((10, 6))
    mask[2, 4:] = 0  # skipped by the full-mask protocols, masked by sparsedrive / uniad
    pred = gt + rng.normal(0, 0.4, gt.shape)
    boxes = [[np.array([[3.0, 4.0, 0.0, 4.0, 2.0, 1.5, 0.0]])] * 6 for _ in range(10)]
    for name in PROTOCOLS:
        full = evaluate_planning(pred, gt, mask, boxes, protocol=name)
        alone = evaluate_l2(pred, gt, mask, name)
        assert alone["table"] == full.table()["L2"], name
        assert alone["num_samples"] == full.num_samples and alone["num_skipped"] == full.num_skipped


@pytest.fixture(scope="module")
def infos_dir(tiny_root, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("multimode") / "infos")
    create_data(tiny_root, "v1.0-mini", out, workers=1, progress=False)
    return out


def _cv(fut: np.ndarray) -> np.ndarray:
    return np.arange(1, 7, dtype=np.float64)[:, None] * fut[0][None, :]


def test_min_over_k_by_hand_under_sparsedrive():
    from ddeval.metrics.diversity import min_over_k_l2

    gt = _straight(1, 2.0)[None]  # 2 m per step
    off = gt[0] + np.array([1.0, 0.0])  # L2 1 at every step, ADE 1
    late = gt[0].copy()
    late[5, 0] += 3.0  # L2 3 at 3 s only, ADE 0.5: the min-ADE candidate
    cands = np.stack([off, late, 2 * gt[0]])[None]
    out = min_over_k_l2(cands, gt)
    assert out["best_mode"].tolist() == [1] and out["minADE"] == pytest.approx([0.5])
    # sparsedrive: avg up to t over steps (1 s = steps 1-2, 2 s = 1-4, 3 s = 1-6)
    res = evaluate_l2(cands[:, 1].astype(np.float32), gt.astype(np.float32), np.ones((1, 6)), "sparsedrive")
    assert res["table"] == pytest.approx([0.0, 0.0, 0.5, 0.5 / 3], abs=1e-6)
    res = evaluate_l2(cands[:, 1], gt, np.ones((1, 6)), "uniad")  # at t: 3 at 3 s
    assert res["table"] == pytest.approx([0.0, 0.0, 3.0, 1.0], abs=1e-6)


def test_score_reports_min_over_k_and_diversity(infos_dir, tmp_path, capsys):
    cache = load_gt_cache(infos_dir, "val")
    toks = cache.tokens
    results = {}
    for i, t in enumerate(toks):
        fut = cache[t].ego_fut
        r = {"plan": _cv(fut).tolist()}
        if i > 0:  # the first sample has no candidates: skipped and counted
            modes = [_cv(fut), fut, 0.5 * _cv(fut)] + ([_cv(fut) + 1.0] if i % 2 else [])  # K = 3 or 4
            r.update(candidates=np.stack(modes).tolist(), scores=np.linspace(1, 0, len(modes)).tolist())
        results[t] = r
    pred, out = str(tmp_path / "mm.json"), str(tmp_path / "score")
    write_predictions(pred, make_meta("mm", camera=False, command=False, command_source="none"), results)
    assert main(["score", "--pred", pred, "--gt", infos_dir, "--out", out]) == 0
    text = capsys.readouterr().out
    doc = json.loads(open(os.path.join(out, "metrics.json")).read())
    mm = doc["multimode"]
    assert (mm["K"], mm["K_values"], mm["num_samples"], mm["num_without_candidates"]) == (None, [3, 4],
                                                                                           len(toks) - 1, 1)
    for name, r in mm["min_over_k_l2"]["protocols"].items():  # the GT is a candidate: the oracle is exact
        assert r["table"] == pytest.approx([0, 0, 0, 0], abs=1e-6), name
        assert r["convention"] == PROTOCOLS[name].l2_convention
        assert r["num_samples"] <= doc["planning"][name]["num_samples"]
    want = np.mean([mode_diversity(np.array(results[t]["candidates"])[None])[0] for t in toks[1:]])
    assert mm["diversity"]["D"] == pytest.approx(want) and mm["diversity"]["name"] == "diffusiondrive_eq1"
    assert "multi-mode (K=3-4; 9 samples with candidates, 1 without, skipped)" in text
    assert "| sparsedrive (avg_up_to_t) |" in text
    assert os.path.isfile(os.path.join(out, "per_sample_multimode.csv"))


def test_score_without_candidates_has_no_multimode(infos_dir, tmp_path, capsys):
    cache = load_gt_cache(infos_dir, "val")
    pred, out = str(tmp_path / "cv.json"), str(tmp_path / "score")
    write_predictions(pred, make_meta("cv", camera=False, command=False, command_source="none"),
                      {t: {"plan": _cv(cache[t].ego_fut).tolist()} for t in cache.tokens})
    assert main(["score", "--pred", pred, "--gt", infos_dir, "--protocol", "sparsedrive", "--out", out]) == 0
    assert "multi-mode" not in capsys.readouterr().out
    assert "multimode" not in json.loads(open(os.path.join(out, "metrics.json")).read())
    assert not os.path.exists(os.path.join(out, "per_sample_multimode.csv"))


def _bench():
    import importlib.util
    import sys

    if "planning_module_time" in sys.modules:
        return sys.modules["planning_module_time"]
    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tools", "benchmarks",
                        "planning_module_time.py")
    spec = importlib.util.spec_from_file_location("planning_module_time", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["planning_module_time"] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_benchmark_finds_and_feeds_the_planning_module():
    import torch
    from torch import nn

    bench = _bench()

    class Head(nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = nn.Linear(4, 2)

        def forward(self, x, scale=1.0):
            return self.lin(x) * scale

    class Model(nn.Module):
        def __init__(self):
            super().__init__()
            self.backbone, self.motion_plan_head = nn.Linear(4, 4), Head()

        def reset(self):
            pass

        def forward(self, batch):
            return self.motion_plan_head(self.backbone(batch["x"]), scale=batch["s"])

    model = Model()
    module, label = bench.planning_module(model)
    assert module is model.motion_plan_head and label == "motion_plan_head"
    assert bench.planning_module(nn.Linear(2, 2)) == (None, "whole model")
    batches = [{"x": torch.ones(1, 4) * i, "s": float(i)} for i in (1, 2)]
    args, kwargs = bench.capture_inputs(model, module, batches)  # the last frame's head inputs
    assert torch.equal(args[0], model.backbone(batches[-1]["x"])) and kwargs == {"scale": 2.0}
    specs = bench.parse_specs(["a=c.py:w/x.pt", "b=d.py"], ["b:model.k=1"])
    assert [(s.name, s.config, s.checkpoint, s.overrides) for s in specs] == [("a", "c.py", "w/x.pt", []),
                                                                              ("b", "d.py", None, ["model.k=1"])]
    with pytest.raises(InputError, match="NAME=CONFIG or NAME=CONFIG:CHECKPOINT"):
        bench.parse_specs(["c.py"], [])
    with pytest.raises(InputError, match=r"NAME:KEY=VALUE with NAME one of \['a'\]"):
        bench.parse_specs(["a=c.py"], ["z:model.k=1"])


def test_benchmark_json_merges_into_compare(infos_dir, tmp_path, capsys):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    timing = str(tmp_path / "timing.json")
    cfg = os.path.join(root, "configs", "baselines", "constant_velocity.py")
    assert _bench().main([f"cv={cfg}", "--infos", infos_dir, "--runs", "50", "--warmup", "2", "--out", timing]) == 0
    assert "| cv | whole model (ConstantVelocity) | 0 |" in capsys.readouterr().out
    doc = json.loads(open(timing).read())
    assert doc["settings"]["runs"] == 50 and doc["models"]["cv"]["runs"] == 50
    cache = load_gt_cache(infos_dir, "val")
    pred, out = str(tmp_path / "cv.json"), str(tmp_path / "score")
    write_predictions(pred, make_meta("cv", camera=False, command=False, command_source="none"),
                      {t: {"plan": _cv(cache[t].ego_fut).tolist()} for t in cache.tokens})
    assert main(["score", "--pred", pred, "--gt", infos_dir, "--protocol", "sparsedrive", "--out", out]) == 0
    capsys.readouterr()
    assert main(["compare", os.path.join(out, "metrics.json"), "--timing", timing]) == 0
    text = capsys.readouterr().out
    line = next(x for x in text.splitlines() if x.startswith("| cv |"))
    assert line.split(" | ")[-1] == "0.000 |" and "plan time / params: the planning module alone" in text
