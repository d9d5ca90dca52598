"""Prediction -> predictions-file result fields (ddeval.eval.results): planning, detection, map and motion."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from ddeval.errors import InputError
from ddeval.eval.predictions import make_meta, validate_result
from ddeval.eval.results import ResultBuilder, model_tasks, perception_results, plan_results
from ddeval.interfaces import Detections, MapPolylines, PlanOutput, Prediction

INFO = {"token": "t", "lidar2ego_translation": [0.0, 0.0, 0.0], "lidar2ego_rotation": [1.0, 0.0, 0.0, 0.0],
        "ego2global_translation": [100.0, 0.0, 0.0], "ego2global_rotation": [1.0, 0.0, 0.0, 0.0]}


def _plan(batch: int = 2) -> PlanOutput:
    plan = torch.arange(batch * 12, dtype=torch.float32).reshape(batch, 6, 2)
    cands = torch.stack([plan, plan + 1, plan + 2], dim=1)  # (B, 3, 6, 2)
    return PlanOutput(plan=plan, candidates=cands, scores=torch.tensor([[0.2, 0.5, 0.3]] * batch))


def test_plan_results_per_token_and_the_command_only_when_read():
    batch = {"token": ["a", "b"], "command": torch.tensor([2, 0])}
    res = plan_results(_plan(), batch, uses_command=True)
    assert list(res) == ["a", "b"]
    assert res["b"]["plan"].dtype == np.float64 and res["b"]["plan"][0].tolist() == [12.0, 13.0]
    assert res["a"]["candidates"].shape == (3, 6, 2) and res["a"]["candidates"][2, 0].tolist() == [2.0, 3.0]
    assert res["a"]["scores"].tolist() == pytest.approx([0.2, 0.5, 0.3])
    assert [res[t]["command"] for t in "ab"] == [2, 0]
    assert "command" not in plan_results(_plan(), batch, uses_command=False)["a"]
    meta = make_meta("m", command=True, command_source="gt_future")
    validate_result("a", {k: v.tolist() if hasattr(v, "tolist") else v for k, v in res["a"].items()}, meta)


def test_plan_results_without_candidates():
    res = plan_results(PlanOutput(plan=torch.zeros(1, 6, 2)), {"token": ["a"]}, uses_command=False)
    assert set(res["a"]) == {"plan"}


def test_model_tasks_default_and_refusal():
    class M:
        pass

    assert model_tasks(M()) == ("planning",)
    bad = M()
    bad.tasks = ("planning", "occupancy")
    with pytest.raises(InputError, match="occupancy"):
        model_tasks(bad)


def test_result_builder_joins_the_sections_of_a_batch():
    det = Detections(torch.tensor([[5.0, 0, 0, 4, 2, 1.5, 0, 0, 0]], dtype=torch.float64), torch.tensor([0.9]),
                     ["car"])
    mp = MapPolylines(points=torch.tensor([[[0.0, 0.0], [1.0, 2.0]]]), scores=torch.tensor([0.7]),
                      labels=["divider"])
    pred = Prediction(plan=_plan(1), detection=[det], map=[mp])
    build = ResultBuilder(("planning", "detection", "map"), [INFO], uses_command=False)
    res = build(pred, {"token": ["t"]})["t"]
    assert set(res) == {"plan", "candidates", "scores", "detection", "map"}
    assert res["detection"][0]["translation"][0] == pytest.approx(105.0)  # lidar x 5 m + ego 100 m east
    assert res["map"][0]["label"] == "divider" and res["map"][0]["points"].tolist() == [[0.0, 0.0], [1.0, 2.0]]
    only_plan = ResultBuilder(("planning",), [INFO], uses_command=False)(pred, {"token": ["t"]})["t"]
    assert set(only_plan) == {"plan", "candidates", "scores"}


def test_motion_rows_follow_the_written_boxes():
    """Boxes 0-3 with scores .5 .2 .9 .7; box 1 (a car 60 m away) is out of the 50 m class range: the file holds
    boxes 2, 3, 0 in that order, and their motion rows (row i filled with i)."""
    boxes = torch.zeros(4, 9, dtype=torch.float64)
    boxes[:, 0] = torch.tensor([5.0, 60.0, -3.0, 10.0])
    boxes[:, 3:6] = torch.tensor([4.0, 2.0, 1.5])
    det = Detections(boxes, torch.tensor([0.5, 0.2, 0.9, 0.7]), ["car"] * 4)
    motion = {"trajectories": torch.arange(4.0)[:, None, None, None].expand(4, 6, 12, 2),
              "probabilities": torch.arange(4.0)[:, None].expand(4, 6)}
    info = {"lidar2ego_translation": [0.0, 0.0, 0.0], "lidar2ego_rotation": [1.0, 0.0, 0.0, 0.0],
            "ego2global_translation": [100.0, 0.0, 0.0], "ego2global_rotation": [1.0, 0.0, 0.0, 0.0]}
    res = perception_results(Prediction(detection=[det], extras={"motion": [motion]}), ["t"], {"t": info},
                             {"car": 50.0}, motion=True)["t"]
    assert [b["translation"][0] for b in res["detection"]] == [97.0, 110.0, 105.0]
    assert res["motion"]["trajectories"][:, 0, 0, 0].tolist() == [2.0, 3.0, 0.0]
    assert res["motion"]["probabilities"][:, 0].tolist() == [2.0, 3.0, 0.0]
    with pytest.raises(InputError, match=r"extras\['motion'\].*expected trajectories \(4, K, 12, 2\)"):
        bad = {"trajectories": torch.zeros(3, 6, 12, 2), "probabilities": torch.zeros(3, 6)}
        perception_results(Prediction(detection=[det], extras={"motion": [bad]}), ["t"], {"t": info}, motion=True)
