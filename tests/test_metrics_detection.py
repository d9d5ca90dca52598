"""Detection metrics through the devkit's DetectionEval on the synthetic nuScenes-format dataset."""
from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest

from ddeval.errors import InputError
from ddeval.metrics.detection import (evaluate_detection, ground_truth_submission, lidar_boxes_to_submission,
                                      split_sample_tokens)

CLASSES = ("car", "truck", "bus", "trailer", "construction_vehicle", "pedestrian", "motorcycle", "bicycle",
           "traffic_cone", "barrier")


_CACHE = {}


def _filtered_gt(nusc, tokens):
    """The GT boxes the devkit keeps after its own filters (independent of ddeval); cached, do not modify."""
    key = (id(nusc), tuple(tokens))
    if key not in _CACHE:
        _CACHE[key] = _load_filtered_gt(nusc, tokens)
    return _CACHE[key]


def _load_filtered_gt(nusc, tokens):
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.common.loaders import add_center_dist, filter_eval_boxes, load_gt_of_sample_tokens
    from nuscenes.eval.detection.data_classes import DetectionBox

    with contextlib.redirect_stderr(io.StringIO()):
        gt = load_gt_of_sample_tokens(nusc, tokens, DetectionBox)
    return filter_eval_boxes(nusc, add_center_dist(nusc, gt), config_factory("detection_cvpr_2019").class_range)


def _as_submission(box, shift_towards_ego=0.0):
    """A devkit DetectionBox as a submission dict, optionally moved towards the ego along the planar ray."""
    t = np.array(box.translation, dtype=np.float64)
    ego = t[:2] - np.array(box.ego_translation[:2])
    ray = (t[:2] - ego) / np.linalg.norm(t[:2] - ego)
    t[:2] -= shift_towards_ego * ray
    return {"translation": t.tolist(), "size": list(box.size), "rotation": list(box.rotation),
            "velocity": np.nan_to_num(box.velocity).tolist(), "detection_name": box.detection_name,
            "detection_score": 1.0, "attribute_name": box.attribute_name}


def _present_classes(nusc, tokens):
    return {b.detection_name for b in _filtered_gt(nusc, tokens).all}


@pytest.fixture(scope="module")
def val_tokens(tiny_nusc):
    return split_sample_tokens(tiny_nusc, "mini_val")


def test_subset_route_equals_devkit_split_eval(tiny_nusc, val_tokens, tmp_path):
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval

    rng = np.random.default_rng(0)
    sub = ground_truth_submission(tiny_nusc, val_tokens)
    for boxes in sub.values():  # make it imperfect so that every metric is exercised
        for b in boxes:
            b["translation"][0] += float(rng.normal(0, 0.5))
            b["detection_score"] = float(rng.random())
    path = tmp_path / "sub.json"
    path.write_text(json.dumps({"meta": {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False,
                                         "use_external": False},
                                "results": {t: [dict(b, sample_token=t) for b in v] for t, v in sub.items()}}))
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        ref = DetectionEval(tiny_nusc, config_factory("detection_cvpr_2019"), str(path), "mini_val",
                            str(tmp_path / "out"), verbose=False).main(0, False)
    mine = evaluate_detection(tiny_nusc, sub, eval_set="mini_val")
    for key in ("eval_time", "meta"):
        ref.pop(key, None)
    assert json.dumps({k: v for k, v in mine.items() if k in ref}, sort_keys=True) == json.dumps(ref, sort_keys=True)
    assert mine["protocol"]["config"] == "detection_cvpr_2019" and mine["protocol"]["num_samples"] == 10
    assert 0.0 < mine["mAP"] < 1.0


def test_ground_truth_as_prediction(tiny_nusc, val_tokens):
    res = evaluate_detection(tiny_nusc, ground_truth_submission(tiny_nusc, val_tokens), sample_tokens=val_tokens)
    present = _present_classes(tiny_nusc, val_tokens)
    assert present and len(present) < 10
    for cls in CLASSES:  # a class without GT gets AP 0 and TP errors 1 from the devkit
        assert res["mean_dist_aps"][cls] == pytest.approx(1.0 if cls in present else 0.0, abs=1e-9)
    assert res["mAP"] == pytest.approx(len(present) / 10)
    # NDS = (5 mAP + sum_tp (1 - min(1, mean_tp))) / 10 with per-class errors 0 (present) / 1 (absent), NaN skipped
    nan = {"orient_err": {"traffic_cone"}, "vel_err": {"traffic_cone", "barrier"},
           "attr_err": {"traffic_cone", "barrier"}}
    tp_means = {}
    for tp in ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err"):
        used = [c for c in CLASSES if c not in nan.get(tp, set())]
        tp_means[tp] = sum(c not in present for c in used) / len(used)
        assert res["tp_errors"][tp] == pytest.approx(tp_means[tp], abs=1e-9)
    nds = (5 * len(present) / 10 + sum(1 - min(1, v) for v in tp_means.values())) / 10
    assert res["NDS"] == pytest.approx(nds, abs=1e-9)


def test_shift_and_drop_degrade_by_the_expected_amount(tiny_nusc, val_tokens):
    present = _present_classes(tiny_nusc, val_tokens)
    boxes = _filtered_gt(tiny_nusc, val_tokens)
    # every kept GT box moved 0.7 m towards the ego (so that no prediction leaves the class range)
    shifted = {t: [_as_submission(b, shift_towards_ego=0.7) for b in boxes[t]] for t in val_tokens}
    res = evaluate_detection(tiny_nusc, shifted, sample_tokens=val_tokens)
    # where same-class GT centres are > 1.4 m apart, each prediction's own GT is strictly its nearest, so a 0.7 m
    # error matches at 1, 2 and 4 m but not at 0.5 m: AP = 3/4, ATE = 0.7
    sparse = set()
    for cls in present:
        gaps = [np.linalg.norm(np.subtract(a.translation[:2], b.translation[:2]))
                for t in val_tokens for i, a in enumerate(boxes[t]) for b in boxes[t][i + 1:]
                if a.detection_name == b.detection_name == cls]
        if min(gaps, default=np.inf) > 1.4:
            sparse.add(cls)
    assert "car" in sparse
    for cls in sparse:
        assert res["label_aps"][cls]["0.5"] == pytest.approx(0.0)
        assert res["mean_dist_aps"][cls] == pytest.approx(0.75)
        assert res["label_tp_errors"][cls]["trans_err"] == pytest.approx(0.7, abs=1e-6)
    assert res["mAP"] <= 0.75 * len(present) / 10 + 1e-9

    # keep every other devkit-filtered GT box of each class: precision 1 up to recall r = k / n, then 0, so
    # AP = #(recall points in [0.11, 1] that are <= r) / 90
    kept, counts = {t: [] for t in val_tokens}, {}
    for t in val_tokens:
        for b in boxes[t]:
            i = counts.get(b.detection_name, 0)
            counts[b.detection_name] = i + 1
            if i % 2 == 0:
                kept[t].append(_as_submission(b))
    res = evaluate_detection(tiny_nusc, kept, sample_tokens=val_tokens)
    rec_axis = np.linspace(0, 1, 101)[11:]
    for cls, n in counts.items():
        r = ((n + 1) // 2) / float(n)
        assert res["mean_dist_aps"][cls] == pytest.approx(np.sum(rec_axis <= r) / 90, abs=1e-12), cls
    assert res["mAP"] < len(present) / 10


def test_hand_built_single_class_ap(tiny_nusc, val_tokens):
    """Cars only: take 2 GT cars of one sample; preds TP (0.9), FP (0.8), TP (0.7); every other sample empty."""
    present = _present_classes(tiny_nusc, val_tokens)
    assert "car" in present
    gt = ground_truth_submission(tiny_nusc, val_tokens)
    n_cars = sum(b.detection_name == "car" for b in _filtered_gt(tiny_nusc, val_tokens).all)
    tok = next(t for t, v in gt.items() if sum(b["detection_name"] == "car" for b in v) >= 2)
    cars = [b for b in gt[tok] if b["detection_name"] == "car"][:2]
    far = dict(cars[0], translation=[cars[0]["translation"][0] + 30.0, *cars[0]["translation"][1:]])
    preds = {t: [] for t in val_tokens}
    preds[tok] = [dict(cars[0], detection_score=0.9), dict(far, detection_score=0.8),
                  dict(cars[1], detection_score=0.7)]
    res = evaluate_detection(tiny_nusc, preds, sample_tokens=val_tokens)
    # devkit: recall = cumTP / n_cars, precision = cumTP / k, interpolated on 101 recall points (right = 0),
    # AP = mean(max(prec[11:] - 0.1, 0)) / 0.9
    rec = np.array([1, 1, 2]) / n_cars
    prec = np.array([1, 1 / 2, 2 / 3])
    p = np.interp(np.linspace(0, 1, 101), rec, prec, right=0)[11:]
    expected = float(np.mean(np.clip(p - 0.1, 0, None))) / 0.9
    for th in ("0.5", "1.0", "2.0", "4.0"):
        assert res["label_aps"]["car"][th] == pytest.approx(expected, abs=1e-12)


def test_one_scene_subset_and_missing_tokens(tiny_nusc):
    scene = tiny_nusc.scene[0]
    tokens, tok = [], scene["first_sample_token"]
    while tok:
        tokens.append(tok)
        tok = tiny_nusc.get("sample", tok)["next"]
    res = evaluate_detection(tiny_nusc, ground_truth_submission(tiny_nusc, tokens), sample_tokens=tokens)
    present = _present_classes(tiny_nusc, tokens)
    assert res["protocol"]["num_samples"] == len(tokens) and res["mAP"] == pytest.approx(len(present) / 10)
    with pytest.raises(InputError, match="missing for 1 of"):
        evaluate_detection(tiny_nusc, ground_truth_submission(tiny_nusc, tokens[1:]), sample_tokens=tokens)


def test_lidar_boxes_to_submission_matches_sparsedrive_box_math(tiny_nusc, val_tokens):
    """Same numbers as SparseDrive's output_to_nusc_box + lidar_nusc_box_to_global (devkit Box, pyquaternion)."""
    from nuscenes.utils.data_classes import Box
    from pyquaternion import Quaternion

    sample = tiny_nusc.get("sample", val_tokens[3])
    sd = tiny_nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    cs = tiny_nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pose = tiny_nusc.get("ego_pose", sd["ego_pose_token"])
    rng = np.random.default_rng(1)
    arr = np.column_stack([rng.uniform(-40, 40, (20, 2)), rng.uniform(-2, 0, 20), rng.uniform(0.5, 5, (20, 3)),
                           rng.uniform(-np.pi, np.pi, 20), rng.normal(0, 3, (20, 2))])
    names = ["car", "pedestrian", "bus", "bicycle", "barrier"] * 4
    out = lidar_boxes_to_submission(arr, np.linspace(0, 1, 20), names, cs["translation"], cs["rotation"],
                                    pose["translation"], pose["rotation"])
    assert len(out) == 20
    for row, name, o in zip(arr, names, out):
        box = Box(row[:3], row[[4, 3, 5]], Quaternion(axis=[0, 0, 1], radians=row[6]), velocity=(*row[7:9], 0.0))
        box.rotate(Quaternion(cs["rotation"]))
        box.translate(np.array(cs["translation"]))
        box.rotate(Quaternion(pose["rotation"]))
        box.translate(np.array(pose["translation"]))
        np.testing.assert_allclose(o["translation"], box.center, atol=1e-9)
        np.testing.assert_allclose(o["size"], box.wlh, atol=1e-12)
        np.testing.assert_allclose(o["velocity"], box.velocity[:2], atol=1e-9)
        q = np.array(o["rotation"])
        assert min(np.abs(q - box.orientation.elements).max(), np.abs(q + box.orientation.elements).max()) < 1e-9
        moving = np.linalg.norm(box.velocity[:2]) > 0.2
        expected = {"car": "vehicle.moving" if moving else "vehicle.parked",
                    "pedestrian": "pedestrian.moving" if moving else "pedestrian.standing",
                    "bus": "vehicle.moving" if moving else "vehicle.stopped",
                    "bicycle": "cycle.with_rider" if moving else "cycle.without_rider", "barrier": ""}[name]
        assert o["attribute_name"] == expected
    far = lidar_boxes_to_submission(np.array([[0, 60.0, 0, 4, 2, 1.5, 0, 0, 0]]), [0.5], ["car"], cs["translation"],
                                    cs["rotation"], pose["translation"], pose["rotation"], class_range={"car": 50})
    assert far == []
