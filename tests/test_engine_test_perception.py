"""`ddeval test` on a perception-only model (stage 1): a predictions file with meta.tasks ["detection", "map"] and no
plans, that `ddeval score` scores for detection and map; GT boxes through the same lidar -> global conversion score
what the devkit gives the GT itself."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
from engine_utils import ROOT, torch_threads

from ddeval.data.info_file import load_infos
from ddeval.cli import main
from ddeval.config import load_config
from ddeval.data.gt_cache import load_gt_cache
from ddeval.data.nuscenes_tables import detection_class_range
from ddeval.eval.results import perception_results
from ddeval.eval.predictions import load_predictions, make_meta, write_predictions
from ddeval.eval.score import score
from ddeval.metrics.detection import evaluate_detection, ground_truth_submission

TINY = os.path.join(ROOT, "configs", "tiny_stage1.py")


def _resample(line, n=20):
    """(N, 2) polyline -> (n, 2) points equally spaced in arc length."""
    line = np.asarray(line, dtype=np.float64)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, line[:, 0]), np.interp(t, s, line[:, 1])], axis=1)


def test_untrained_tiny_stage1_test_then_score(infos, tmp_path, capsys):
    torch.manual_seed(0)
    model = load_config(TINY, [f"data.infos_dir={infos}"]).model.build()
    assert model.tasks == ("detection", "map")
    ckpt = str(tmp_path / "untrained.pt")
    torch.save(model.state_dict(), ckpt)
    out = str(tmp_path / "p.json")
    with torch_threads(1):  # 176 x 64 frames, half the config's: what is checked does not depend on their size
        assert main(["--quiet", "test", TINY, "--data", infos, "--checkpoint", ckpt, "--out", out,
                     "--set", "data.input_size=(176,64)", "--device", "cpu"]) == 0
    preds = load_predictions(out)
    assert preds.meta["tasks"] == ["detection", "map"] and preds.meta["num_samples"] == len(preds.results) == 10
    raw = json.loads(open(out).read())["results"]
    recs = {r["token"]: r for r in load_infos(os.path.join(infos, "val.pkl"))[0]}
    for tok, r in preds.results.items():
        assert r.plan is None and "plan" not in raw[tok]
        assert 0 < len(r.detection) <= 60 and len(r.map_labels) == 10  # det_num_output 60, 10 map anchors
        # global frame: the boxes sit around the ego's global position (tens of metres), not the lidar origin
        ego = np.asarray(recs[tok]["ego2global_translation"][:2])
        centres = np.array([b["translation"][:2] for b in r.detection])
        assert np.linalg.norm(centres - ego, axis=1).max() < 80 and np.abs(ego).max() > 100
    capsys.readouterr()
    assert main(["score", "--pred", out, "--gt", infos, "--out", str(tmp_path / "m")]) == 0
    text = capsys.readouterr().out
    assert "no planning in the file's tasks" in text and "protocol " not in text
    assert "detection (nuscenes_detection" in text and "map (sparsedrive_map" in text
    doc = json.loads((tmp_path / "m" / "metrics.json").read_text())  # what the command printed, as written
    assert doc["planning"] == {} and doc["tasks"] == ["detection", "map"]
    assert doc["gt"]["scored_parts"] == {"detection": 10, "map": 10, "motion": 0}
    assert 0 <= doc["detection"]["mAP"] < 0.05 and 0 <= doc["map"]["mAP"] < 0.05  # untrained: ~0


def test_gt_boxes_through_the_conversion_score_as_the_gt(infos, tiny_nusc, tmp_path):
    """The decoded layout [x, y, z, w(along heading), l, h, yaw, vx, vy, vz] of `predict`, fed with the GT, goes
    through `SparsePerception.infer` + `perception_results` and the devkit scores it as the GT itself."""
    from nuscenes.eval.detection.constants import DETECTION_NAMES

    recs, _ = load_infos(os.path.join(infos, "val.pkl"))
    names_all = list(DETECTION_NAMES)
    from ddeval.vocab import DETECTION_CLASSES

    cache = load_gt_cache(infos, "val")
    decoded = []
    for r in recs:
        names = np.asarray(r["gt_names"]).reshape(-1)
        keep = np.isin(names, names_all) & ((np.asarray(r["num_lidar_pts"]) + np.asarray(r["num_radar_pts"])) > 0)
        boxes = np.asarray(r["gt_boxes"], dtype=np.float64).reshape(-1, 7)[keep]  # [x, y, z, l, w, h, yaw]
        vel = np.nan_to_num(np.asarray(r["gt_velocity"], dtype=np.float64).reshape(-1, 2)[keep])
        dec = np.concatenate([boxes, vel, np.zeros((len(boxes), 1))], axis=1)  # index 3 = along the heading
        decoded.append({"token": r["token"], "boxes_3d": torch.from_numpy(dec).float(),
                        "scores_3d": torch.ones(len(dec)),
                        "labels_3d": torch.tensor([DETECTION_CLASSES.index(n) for n in names[keep]], dtype=torch.long)})
        annos = cache.map_annos(cache.index_of(r["token"]))  # GT polylines, lidar frame, resampled to 20 points
        lines = [(k, _resample(line)) for k in (0, 1, 2) for line in annos[k] if len(line) >= 2]
        decoded[-1].update(vectors=torch.tensor(np.stack([p for _, p in lines])).float(),
                           map_scores=torch.ones(len(lines)), map_labels=torch.tensor([k for k, _ in lines]))
    assert sum(len(d["boxes_3d"]) for d in decoded) > 0
    model = load_config(TINY, [f"data.infos_dir={infos}"]).model.build()
    model.predict = lambda batch: decoded  # the GT in place of the network's output
    pred = model.infer({})
    assert pred.plan is None and len(pred.detection) == len(pred.map) == len(recs)
    tokens = [r["token"] for r in recs]
    res = perception_results(pred, tokens, {r["token"]: r for r in recs}, detection_class_range())

    want = evaluate_detection(tiny_nusc, ground_truth_submission(tiny_nusc, tokens), sample_tokens=tokens)
    pred = str(tmp_path / "gt.json")
    write_predictions(pred, make_meta("gt-through-conversion", command=False, command_source="none",
                                      tasks=["detection", "map"]), res)
    doc = score(pred, infos)
    assert doc["map"]["mAP"] == pytest.approx(1.0)
    got = doc["detection"]
    assert want["mAP"] > 0 and got["mAP"] == pytest.approx(want["mAP"])
    assert got["mean_dist_aps"] == pytest.approx(want["mean_dist_aps"])
    for err in ("trans_err", "scale_err", "orient_err", "vel_err"):  # attributes differ (SparseDrive's rule)
        assert got["tp_errors"][err] == pytest.approx(want["tp_errors"][err], abs=1e-3), err
    # per present class the geometry is exact: swapping l and w (the layout mistake) would show up as a scale error
    present = [c for c, ap in want["mean_dist_aps"].items() if ap > 0]
    assert present and all(got["mean_dist_aps"][c] == pytest.approx(1.0) for c in present)
    for c in present:
        for err in ("trans_err", "scale_err", "orient_err"):
            assert got["label_tp_errors"][c][err] < 1e-3, (c, err)
