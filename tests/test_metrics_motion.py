"""Motion metrics (SparseDrive's minADE / minFDE / MR / EPA): GT as prediction, hand cases, greedy cross-check."""
from __future__ import annotations

import numpy as np
import pytest

from ddeval.eval.predictions import load_predictions, make_meta, write_predictions
from ddeval.metrics.detection import split_sample_tokens
from ddeval.metrics.motion import (MotionGT, MotionPredictions, _greedy_match, ego_positions, evaluate_motion,
                                   motion_gt_from_nusc, motion_predictions_from)


def _straight(n=12, x=0.0):
    return np.column_stack([np.full(12, x), np.arange(1, 13, dtype=float)])[:n]


def _one_car(valid=12):
    traj = np.zeros((1, 12, 2))
    traj[0, :valid] = _straight(valid)
    return MotionGT(sample=np.array([0]), name=np.array(["car"], dtype=object), xy=np.array([[10.0, 5.0]]),
                    num_pts=np.array([5]), traj=traj, valid=np.array([valid]))


def _preds(xy, modes, score=0.9):
    modes = np.asarray(modes, dtype=float)
    return MotionPredictions(sample=np.zeros(len(xy), dtype=int), name=np.array(["car"] * len(xy), dtype=object),
                             score=np.full(len(xy), score), xy=np.asarray(xy, dtype=float), traj=modes)


EGO = np.array([[0.0, 0.0]])


def test_hand_computed_single_agent():
    gt = _one_car()
    modes = np.stack([_straight() + [1.0, 0.0], _straight() + [3.0, 0.0]])[None]  # 1 m and 3 m lateral errors
    res = evaluate_motion(gt, _preds([[10.5, 5.0]], modes), EGO)["car"]
    assert (res["min_ade_err"], res["min_fde_err"], res["miss_rate_err"], res["EPA"]) == pytest.approx((1, 1, 0, 1))
    modes = np.stack([_straight() + [2.5, 0.0]] * 2)[None]  # every mode 2.5 m off: a miss, and no EPA hit
    res = evaluate_motion(gt, _preds([[10.5, 5.0]], modes), EGO)["car"]
    assert (res["min_ade_err"], res["miss_rate_err"], res["EPA"]) == pytest.approx((2.5, 1.0, 0.0))
    # a drift growing to 3 m at the end: ADE = mean(0.25 k) = 1.625, FDE = 3, missed (max error 3 > 2)
    drift = _straight() + np.column_stack([0.25 * np.arange(1, 13), np.zeros(12)])
    res = evaluate_motion(gt, _preds([[10.0, 5.0]], drift[None, None]), EGO)["car"]
    assert (res["min_ade_err"], res["min_fde_err"], res["miss_rate_err"]) == pytest.approx((1.625, 3.0, 1.0))


def test_false_positives_and_unmatched_centres_lower_epa():
    gt = _one_car()
    good = _straight()[None]
    preds = _preds([[10.0, 5.0], [30.0, 5.0]], np.stack([good, good]))  # the second is 20 m from any GT
    res = evaluate_motion(gt, preds, EGO)["car"]
    assert res["EPA"] == pytest.approx((1 - 0.5 * 1) / 1) and res["min_ade_err"] == pytest.approx(0.0)
    # a centre 2 m away is not a match (strict <): a false positive, EPA = -0.5, TP errors 1 (devkit no-match)
    res = evaluate_motion(gt, _preds([[12.0, 5.0]], good[None]), EGO)["car"]
    assert (res["EPA"], res["min_ade_err"], res["miss_rate_err"]) == pytest.approx((-0.5, 1.0, 1.0))
    # out of the 50 m car range, GT and predictions are dropped: no GT -> NaN (the reference raises)
    res = evaluate_motion(gt, _preds([[10.0, 5.0]], good[None]), np.array([[100.0, 0.0]]))["car"]
    assert res["num_gts"] == 0 and np.isnan(res["EPA"])


def test_short_and_empty_gt_futures():
    gt = _one_car(valid=3)  # errors over the 3 valid steps only; FDE at step 3
    modes = np.stack([_straight() + [1.0, 0.0]])[None].copy()
    modes[0, 0, 3:] += 50.0
    res = evaluate_motion(gt, _preds([[10.0, 5.0]], modes), EGO)["car"]
    assert (res["min_ade_err"], res["min_fde_err"], res["EPA"]) == pytest.approx((1.0, 1.0, 1.0))
    gt = _one_car(valid=0)  # no future: errors 0 but never an EPA hit
    res = evaluate_motion(gt, _preds([[10.0, 5.0]], modes), EGO)["car"]
    assert (res["min_ade_err"], res["min_fde_err"], res["miss_rate_err"], res["EPA"]) == pytest.approx((0, 0, 0, 0))


def _loop_greedy(p_sample, p_xy, order, g_sample, g_xy, th):
    """The devkit's accumulate loop, written out for the cross-check."""
    taken, match = set(), np.full(len(p_sample), -1)
    for i in order:
        best, best_j = np.inf, None
        for j in np.nonzero(g_sample == p_sample[i])[0]:
            d = np.linalg.norm(p_xy[i] - g_xy[j])
            if j not in taken and d < best:
                best, best_j = d, j
        if best < th:
            taken.add(best_j)
            match[i] = best_j
    return match


def test_vectorised_greedy_equals_loop():
    rng = np.random.default_rng(0)
    for _ in range(20):
        p, g, s = rng.integers(1, 40), rng.integers(1, 30), rng.integers(1, 5)
        p_sample, g_sample = np.sort(rng.integers(0, s, p)), np.sort(rng.integers(0, s, g))
        p_xy, g_xy = rng.uniform(0, 8, (p, 2)), rng.uniform(0, 8, (g, 2))
        order = rng.permutation(p)
        np.testing.assert_array_equal(_greedy_match(p_sample, p_xy, order, g_sample, g_xy, 2.0),
                                      _loop_greedy(p_sample, p_xy, order, g_sample, g_xy, 2.0))


def test_ground_truth_as_prediction_on_synthetic_nuscenes(tiny_nusc, tmp_path):
    from nuscenes.eval.detection.utils import category_to_detection_name

    tokens = split_sample_tokens(tiny_nusc, "mini_val")
    gt = motion_gt_from_nusc(tiny_nusc, tokens)
    assert gt.traj.shape[1:] == (12, 2) and 0 < gt.valid.max() <= 12 and (gt.valid == 0).any()  # 10-sample scenes
    results, g = {}, 0
    for tok in tokens:
        dets, trajs = [], []
        for ann_tok in tiny_nusc.get("sample", tok)["anns"]:
            ann = tiny_nusc.get("sample_annotation", ann_tok)
            name = category_to_detection_name(ann["category_name"])
            if name is None:
                continue
            if ann["num_lidar_pts"] + ann["num_radar_pts"] == 0:  # a perfect detector of what the sensors see:
                g += 1  # submitting unseen objects would add false positives (EPA penalises them)
                continue
            dets.append({"translation": ann["translation"], "size": ann["size"], "rotation": ann["rotation"],
                         "velocity": [0.0, 0.0], "detection_name": name, "detection_score": 0.9,
                         "attribute_name": ""})
            trajs.append(np.repeat(gt.traj[g][None], 6, axis=0))
            g += 1
        results[tok] = {"plan": np.zeros((6, 2)), "detection": dets,
                        "motion": {"trajectories": np.array(trajs).reshape(len(dets), 6, 12, 2),
                                   "probabilities": np.full((len(dets), 6), 1 / 6)}}
    path = str(tmp_path / "p.json")
    write_predictions(path, make_meta("gt-oracle"), results)
    preds = load_predictions(path, expected_tokens=tokens)
    res = evaluate_motion(gt, motion_predictions_from(preds, tokens), ego_positions(tiny_nusc, tokens))
    ego = ego_positions(tiny_nusc, tokens)
    for cls, rng_m in (("car", 50.0), ("pedestrian", 40.0)):
        keep = ((gt.name == cls) & (gt.num_pts != 0)
                & (np.linalg.norm(gt.xy - ego[gt.sample], axis=1) < rng_m))
        assert res[cls]["num_gts"] == keep.sum() > 0
        assert (res[cls]["min_ade_err"], res[cls]["min_fde_err"], res[cls]["miss_rate_err"]) == (0.0, 0.0, 0.0)
        # EPA's maximum: the fraction of kept GT agents with at least one future step
        assert res[cls]["EPA"] == pytest.approx((gt.valid[keep] > 0).mean())
    assert res["protocol"]["name"] == "sparsedrive_motion" and res["car_EPA"] == res["car"]["EPA"]
