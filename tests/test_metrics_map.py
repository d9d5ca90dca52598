"""Map AP with Chamfer thresholds (SparseDrive's rule): hand-computed distances, known APs, loop cross-check."""
from __future__ import annotations

import numpy as np
import pytest

from ddeval.metrics.map_ap import (average_precision, chamfer_distance_matrix, evaluate_map, match_predictions,
                                   resample_polylines, simplify_polylines)


def _line(x0, y0, x1, y1, n=5):
    return np.column_stack([np.linspace(x0, x1, n), np.linspace(y0, y1, n)])


def _gt():
    return {"t0": {"ped_crossing": [np.array([[0, 0], [4, 0], [4, 3], [0, 3], [0, 0.0]])],
                   "divider": [_line(-5, -20, -5, 20), _line(5, -20, 5, 20)], "boundary": [_line(-10, -30, -10, 30)]},
            "t1": {0: [np.array([[1, 10], [5, 10], [5, 13], [1, 13], [1, 10.0]])], 1: [_line(0, 0, 2, 25)], 2: []}}


def _as_pred(gt, offset=0.0):
    out = {}
    for tok, entry in gt.items():
        labels, points = [], []
        for key, lines in entry.items():
            name = key if isinstance(key, str) else ("ped_crossing", "divider", "boundary")[key]
            labels += [name] * len(lines)
            points += [np.asarray(line) + [offset, 0.0] for line in lines]
        out[tok] = {"labels": labels, "points": points, "scores": np.linspace(0.9, 0.5, len(labels))}
    return out


def test_resample_equal_arc_length():
    pts = resample_polylines([np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])], 8)
    assert pts.shape == (1, 8, 2)
    seg = np.linalg.norm(np.diff(pts[0], axis=0), axis=1)
    np.testing.assert_allclose(pts[0, [0, -1]], [[0, 0], [3, 4]])
    np.testing.assert_allclose(seg[[0, 1, 4, 5, 6]], 1.0)  # steps of 7/7 m, except the one across the corner
    assert simplify_polylines([_line(0, 0, 10, 0, 11)])[0].tolist() == [[0, 0], [10, 0]]


def test_chamfer_hand_computed():
    a = resample_polylines([_line(0, 0, 10, 0)], 200)
    parallel = resample_polylines([_line(0, 1.0, 10, 1.0)], 200)
    adjacent = resample_polylines([_line(10, 0, 20, 0)], 200)
    d = chamfer_distance_matrix(a, np.concatenate([parallel, adjacent, a]))
    # parallel at 1 m: every nearest distance is 1; collinear neighbour: the mean of (10 - x) over x in [0, 10] = 5
    np.testing.assert_allclose(d, [[1.0, 5.0, 0.0]], atol=1e-6)


def test_ground_truth_as_prediction_and_known_offsets():
    gt = _gt()
    res = evaluate_map(_as_pred(gt), gt)
    assert res["mAP"] == pytest.approx(1.0) and all(res[c] == pytest.approx(1.0) for c in ("divider", "boundary"))
    assert res["per_class"]["divider"]["num_gts"] == 3 and res["protocol"]["thresholds"] == [0.5, 1.0, 1.5]
    # a 0.75 m lateral offset of straight lines gives a Chamfer distance of about 0.75: FP at 0.5, TP at 1.0, 1.5
    res = evaluate_map(_as_pred(gt, 0.75), gt)
    for cls in ("divider", "boundary"):
        row = res["per_class"][cls]
        assert (row["AP@0.5"], row["AP@1.0"], row["AP@1.5"]) == (0.0, 1.0, 1.0) and row["AP"] == pytest.approx(2 / 3)


def test_nearest_only_matching_and_ap_rule():
    gt = {"t": {"divider": [_line(0, 0, 0, 10)]}}
    near = _line(0.1, 0, 0.1, 10)
    # higher-scored false positive before the true positive: precision 1/2 at recall 1 -> AP 0.5
    pred = {"t": {"labels": ["divider"] * 2, "points": [_line(20, 0, 20, 10), near], "scores": np.array([0.9, 0.5])}}
    assert evaluate_map(pred, gt)["per_class"]["divider"]["AP@1.5"] == pytest.approx(0.5)
    # two predictions on one GT: the second is a false positive after recall 1, AP stays 1
    pred = {"t": {"labels": ["divider"] * 2, "points": [near, near + 0.05], "scores": np.array([0.9, 0.8])}}
    assert evaluate_map(pred, gt)["per_class"]["divider"]["AP@0.5"] == pytest.approx(1.0)
    # a sample without predictions still counts its GT: recall 1/2 -> AP 0.5
    gt2 = {"a": {"divider": [_line(0, 0, 0, 10)]}, "b": {"divider": [_line(0, 0, 0, 10)]}}
    pred = {"a": {"labels": ["divider"], "points": [near], "scores": np.array([0.9])}}
    assert evaluate_map(pred, gt2)["per_class"]["divider"]["AP@1.0"] == pytest.approx(0.5)
    # no fallback to the second-nearest GT when the nearest is taken
    d = np.array([[0.1, 0.4], [0.2, 0.3]])
    assert match_predictions(d, np.array([0.9, 0.8]), (0.5,)).tolist() == [[True, False]]


def _loop_match(dist, scores, thr):
    """SparseDrive's instance_match loop, written out for the cross-check."""
    tp = np.zeros(len(scores), dtype=bool)
    covered = set()
    for i in np.argsort(-scores):
        j = int(dist[i].argmin())
        if dist[i, j] <= thr and j not in covered:
            covered.add(j)
            tp[i] = True
    return tp


def test_vectorised_matching_equals_loop():
    rng = np.random.default_rng(0)
    for _ in range(50):
        m, n = rng.integers(1, 12), rng.integers(1, 8)
        dist, scores = rng.uniform(0, 2, (m, n)), rng.random(m)
        got = match_predictions(dist, scores, (0.5, 1.0, 1.5))
        for k, thr in enumerate((0.5, 1.0, 1.5)):
            assert got[k].tolist() == _loop_match(dist, scores, thr).tolist()


def test_average_precision_envelope():
    # recall 0.5 at precision 1, then recall 1 at precision 0.5: area 0.5 * 1 + 0.5 * 0.5
    assert average_precision(np.array([0.5, 0.5, 1.0]), np.array([1.0, 0.5, 2 / 3])) == pytest.approx(0.5 + 0.5 * 2 / 3)
    assert average_precision(np.zeros(0), np.zeros(0)) == 0.0
