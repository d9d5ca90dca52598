"""Online-map average precision with Chamfer-distance thresholds, exactly as SparseDrive evaluates it.

Reference: swc-17/SparseDrive@ec0225d ``projects/mmdet3d_plugin/datasets/evaluation/map/vector_eval.py``
(``VectorEvaluate``), ``AP.py`` (``instance_match``, ``average_precision``), ``distance.py``
(``chamfer_distance_batch``) and the GT side ``datasets/pipelines/vectorize.py`` (``VectorizeMap`` with
``simplify=True`` in ``eval_pipeline``). The rule, per class (ped_crossing, divider, boundary):

1. **GT**: each raw polyline (lidar frame, m) is simplified with ``LineString.simplify(0.2, preserve_topology=True)``.
2. **Resampling**: GT and predicted polylines are resampled to 200 points equally spaced in arc length
   (``np.linspace(0, length, 200)`` + shapely ``interpolate``); closed polylines are treated as lines.
3. **Chamfer distance** between two resampled lines A, B (P = 200 points each):
   ``(sum_a min_b |a - b| + sum_b min_a |a - b|) / (2 P)`` -- the symmetric mean nearest-point distance, computed
   with ``torch.cdist`` as the reference does (so identical points give ~1e-7, not exactly 0).
4. **Matching per sample and threshold** (0.5, 1.0, 1.5 m): every prediction looks only at its *nearest* GT. In
   descending score order a prediction is a true positive if that distance is <= threshold and the nearest GT is
   not yet taken; otherwise (too far, or nearest GT taken -- there is no fallback to the second nearest) it is a
   false positive.
5. **AP**: all samples' predictions of the class sorted by score; recall = cumTP / max(#GT, eps),
   precision = cumTP / max(cumTP + cumFP, eps); AP is the area under the monotone (right-to-left maximum)
   precision envelope (VOC "area" rule).
6. Class AP = mean over the three thresholds; ``mAP`` = mean over the classes (= SparseDrive's ``mAP_normal``).

Samples with no prediction count with an empty list (SparseDrive aligns predictions to the GT tokens). Matching and
AP are vectorised; the Chamfer matrix is one ``torch.cdist`` per (sample, class), as in the reference.
"""
from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import shapely
import torch
from ddeval.vocab import MAP_CLASSES

__all__ = ["MAP_CLASSES", "THRESHOLDS", "INTERP_NUM", "GT_SIMPLIFY", "resample_polylines", "simplify_polylines",
           "chamfer_distance_matrix", "match_predictions", "average_precision", "evaluate_map",
           "map_predictions_from"]

THRESHOLDS: Tuple[float, ...] = (0.5, 1.0, 1.5)
INTERP_NUM = 200
GT_SIMPLIFY = 0.2
_REFERENCE = ("swc-17/SparseDrive@ec0225d: projects/mmdet3d_plugin/datasets/evaluation/map/vector_eval.py, AP.py, "
              "distance.py; datasets/pipelines/vectorize.py (VectorizeMap simplify=True)")


def _linestrings(lines: Sequence[np.ndarray]) -> np.ndarray:
    """Shapely LineStrings from (n_i, 2) arrays, built in one vectorised call."""
    if len(lines) == 0:
        return np.empty(0, dtype=object)
    coords = np.concatenate([np.asarray(line, dtype=np.float64)[:, :2] for line in lines])
    idx = np.repeat(np.arange(len(lines)), [len(line) for line in lines])
    return shapely.linestrings(coords, indices=idx)


def simplify_polylines(lines: Sequence[np.ndarray], tolerance: float = GT_SIMPLIFY) -> List[np.ndarray]:
    """``LineString.simplify(tolerance, preserve_topology=True)`` of each (n_i, 2) polyline (the GT side)."""
    geoms = shapely.simplify(_linestrings(lines), tolerance, preserve_topology=True)
    if len(geoms) == 0:
        return []
    coords, idx = shapely.get_coordinates(geoms, return_index=True)
    return np.split(coords, np.cumsum(np.bincount(idx, minlength=len(geoms)))[:-1])


def resample_polylines(lines: Sequence[np.ndarray], num_pts: int = INTERP_NUM) -> np.ndarray:
    """Resample polylines to ``num_pts`` points equally spaced in arc length.

    Args:
        lines: L arrays (n_i >= 2, 2), metres.
        num_pts: points per output line.

    Returns:
        (L, num_pts, 2) float64; point k of line i is at arc length ``linspace(0, length_i, num_pts)[k]``.
    """
    if len(lines) == 0:
        return np.zeros((0, num_pts, 2))
    geoms = _linestrings(lines)
    length = shapely.length(geoms)
    dist = np.arange(num_pts, dtype=np.float64)[None, :] * (length / (num_pts - 1))[:, None]  # = np.linspace
    dist[:, -1] = length
    pts = shapely.line_interpolate_point(np.repeat(geoms, num_pts), dist.ravel())
    return shapely.get_coordinates(pts).reshape(len(lines), num_pts, 2)


def chamfer_distance_matrix(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Chamfer distances between resampled lines.

    Args:
        pred: (M, P, 2) resampled predicted lines, m.
        gt: (N, P, 2) resampled GT lines, m.

    Returns:
        (M, N) float64: ``(sum_p min_q |a_p - b_q| + sum_q min_p |a_p - b_q|) / (2 P)``.
    """
    m, p, d = pred.shape
    n = gt.shape[0]
    dist = torch.cdist(torch.as_tensor(pred).reshape(-1, d), torch.as_tensor(gt).reshape(-1, d), p=2)
    dist = dist.reshape(m, p, n, p).permute(2, 0, 1, 3)  # (N, M, P, P): [gt, pred, pred point, gt point]
    d1 = dist.min(-1)[0].sum(-1)
    d2 = dist.min(-2)[0].sum(-1)
    return ((d1 + d2).transpose(0, 1) / (2 * p)).numpy()


def match_predictions(dist: np.ndarray, scores: np.ndarray, thresholds: Sequence[float] = THRESHOLDS
                      ) -> np.ndarray:
    """SparseDrive's ``instance_match``: true positives of one sample's predictions of one class.

    Args:
        dist: (M, N) Chamfer distances, prediction x GT.
        scores: (M,) confidences.
        thresholds: distance thresholds (m).

    Returns:
        (len(thresholds), M) bool, True = true positive (every other prediction is a false positive).
    """
    m, n = dist.shape
    tp = np.zeros((len(thresholds), m), dtype=bool)
    if m == 0 or n == 0:
        return tp
    nearest, dmin = dist.argmin(1), dist.min(1)
    order = np.argsort(-np.asarray(scores))
    for k, thr in enumerate(thresholds):
        cand = order[dmin[order] <= thr]  # in score order; the first of each nearest GT wins it
        _, first = np.unique(nearest[cand], return_index=True)
        tp[k, cand[first]] = True
    return tp


def average_precision(recalls: np.ndarray, precisions: np.ndarray) -> float:
    """Area under the precision envelope (VOC "area" rule of SparseDrive's ``average_precision``)."""
    mrec = np.concatenate([[0.0], recalls, [1.0]])
    mpre = np.concatenate([[0.0], precisions, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    ind = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[ind + 1] - mrec[ind]) * mpre[ind + 1]))


def _class_lines(entry: Mapping[Any, Any], cls: str) -> Sequence[np.ndarray]:
    """GT polylines of one class from ``{name or label index: [polylines]}``."""
    idx = MAP_CLASSES.index(cls)
    return entry.get(cls, entry.get(idx, entry.get(str(idx), [])))


def map_predictions_from(predictions: Any) -> Dict[str, Dict[str, Any]]:
    """``{token: {"labels", "points", "scores"}}`` from a :class:`ddeval.eval.predictions.Predictions`."""
    return {tok: {"labels": r.map_labels, "points": r.map_points, "scores": r.map_scores}
            for tok, r in predictions.results.items() if r.map_labels is not None}


def evaluate_map(predictions: Mapping[str, Mapping[str, Any]],
                 ground_truth: Mapping[str, Mapping[Any, Sequence[np.ndarray]]],
                 sample_tokens: Optional[Sequence[str]] = None, thresholds: Sequence[float] = THRESHOLDS,
                 num_pts: int = INTERP_NUM, gt_simplify: Optional[float] = GT_SIMPLIFY) -> Dict[str, Any]:
    """Map AP of vectorised map predictions (SparseDrive's ``VectorEvaluate.evaluate``).

    Args:
        predictions: token -> ``{"labels": P names, "points": P arrays (n_i >= 2, 2), "scores": (P,)}``, lidar
            frame, m (see :func:`map_predictions_from`). Tokens without an entry have no predictions.
        ground_truth: token -> ``{class name or label index 0/1/2: [raw (n_i, 2) polylines]}``, lidar frame (the
            ``map_annos`` of the info records).
        sample_tokens: samples to score (default: the GT tokens, in order).
        thresholds: Chamfer thresholds in m.
        num_pts: resampling size.
        gt_simplify: simplification tolerance of the GT (None = do not simplify).

    Returns:
        ``{"ped_crossing", "divider", "boundary"}`` APs, ``mAP``, ``per_class`` (``AP@thr``, ``AP``, ``num_gts``,
        ``num_preds``) and ``protocol`` (the card of this evaluation).
    """
    tokens = list(ground_truth) if sample_tokens is None else list(sample_tokens)
    per_class: Dict[str, Dict[str, float]] = {}
    for cls in MAP_CLASSES:
        tp_all, score_all, n_gt, n_pred = [], [], 0, 0
        for tok in tokens:
            gt_lines = list(_class_lines(ground_truth.get(tok, {}), cls))
            if gt_simplify is not None:
                gt_lines = simplify_polylines(gt_lines, gt_simplify)
            pred = predictions.get(tok)
            if pred is not None and len(pred["labels"]):
                sel = np.nonzero(np.asarray(pred["labels"], dtype=object) == cls)[0]
                pred_lines = [pred["points"][i] for i in sel]
                scores = np.asarray(pred["scores"], dtype=np.float64)[sel]
            else:
                pred_lines, scores = [], np.zeros(0)
            n_gt += len(gt_lines)
            n_pred += len(pred_lines)
            if len(pred_lines) == 0:
                continue
            if gt_lines:
                dist = chamfer_distance_matrix(resample_polylines(pred_lines, num_pts),
                                               resample_polylines(gt_lines, num_pts))
            else:
                dist = np.zeros((len(pred_lines), 0))
            tp_all.append(match_predictions(dist, scores, thresholds))
            score_all.append(scores)
        tp = np.concatenate(tp_all, axis=1) if tp_all else np.zeros((len(thresholds), 0), dtype=bool)
        score = np.concatenate(score_all) if score_all else np.zeros(0)
        order = np.argsort(-score)
        eps = np.finfo(np.float32).eps
        row: Dict[str, float] = {"num_gts": n_gt, "num_preds": n_pred}
        for k, thr in enumerate(thresholds):
            ctp = np.cumsum(tp[k, order].astype(np.float64))
            cfp = np.cumsum((~tp[k, order]).astype(np.float64))
            rec = ctp / np.maximum(n_gt, eps)
            prec = ctp / np.maximum(ctp + cfp, eps)
            row[f"AP@{float(thr)}"] = average_precision(rec, prec)
        row["AP"] = float(np.mean([row[f"AP@{float(t)}"] for t in thresholds]))
        per_class[cls] = row
    out: Dict[str, Any] = {cls: per_class[cls]["AP"] for cls in MAP_CLASSES}
    out["mAP"] = float(np.mean([per_class[c]["AP"] for c in MAP_CLASSES]))
    out["per_class"] = per_class
    out["protocol"] = {"name": "sparsedrive_map", "version": "1.0", "reference": _REFERENCE,
                       "thresholds": [float(t) for t in thresholds], "interp_num": num_pts,
                       "gt_simplify": gt_simplify, "distance": "chamfer", "classes": list(MAP_CLASSES),
                       "frame": "lidar", "num_samples": len(tokens)}
    return out
