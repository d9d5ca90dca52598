"""Motion-forecasting metrics (minADE, minFDE, miss rate, EPA) exactly as SparseDrive evaluates them.

Reference: swc-17/SparseDrive@ec0225d ``projects/mmdet3d_plugin/datasets/evaluation/motion/motion_utils.py``
(``load_gt``, ``accumulate``, ``prediction_metrics``, ``traj_fde``), ``motion_eval_uniad.py`` (``MotionEval``) and
``nuscenes_3d_dataset.py`` (``format_motion_results``, ``eval_mode.motion_threshhold = 0.2``). It follows UniAD's.

The rule:

* **Classes.** Detection names are merged: car, truck, construction_vehicle, bus, trailer, motorcycle, bicycle ->
  ``car``; pedestrian -> ``pedestrian``; barrier, traffic_cone -> ``barrier``. Only ``car`` and ``pedestrian`` are
  reported.
* **Filters** (devkit ``filter_eval_boxes`` with the ``detection_cvpr_2019`` ranges of the *merged* name: car 50 m,
  pedestrian 40 m, barrier 30 m): a box is kept if its planar distance to the ego pose is ``<`` the range; GT boxes
  also need ``num_lidar_pts + num_radar_pts != 0``. Predictions need a detection score ``>= 0.2``.
* **GT futures**: the devkit ``PredictHelper.get_future_for_agent(..., seconds=6, in_agent_frame=True)`` mapped back
  with the box pose in the LIDAR_TOP frame: up to 12 absolute waypoints (fewer near the end of the instance).
* **Matching** (per class, detection style): predictions in descending score (ties: later first); each takes the
  nearest untaken GT of its sample by planar centre distance (global frame) if that is ``< 2 m``.
* **Per matched pair** over the GT's n valid steps and the K predicted modes: minADE = min_k mean_t |d|;
  minFDE = min_k |d| at step n; miss = (min_k max_t |d|) > 2 m. A GT without future steps gives 0, 0, not missed.
* **Reported minADE / minFDE / MR** are devkit TP metrics: the running mean over matches (in score order) is
  interpolated at the 101 recall points and averaged from recall 0.1 to the maximum recall (1.0 when the maximum
  recall is below 0.11).
* **EPA** = (#pairs matched by a second greedy pass that also requires the nearest GT's min-over-modes FDE at
  ``min(n, 12)`` to be ``< 2 m``, and a GT without future never matches - #false positives of the first pass / 2)
  / #GT. With perfect predictions it is the fraction of GT agents that have at least one future step.

Where the reference crashes (a class with no GT, or with no match at all) we return NaN for every metric (no GT) and
1.0 for minADE / minFDE / MR with EPA = -0.5 #FP / #GT (no match; the values the code would produce).

The matching is vectorised over samples (one step per score rank); the per-pair errors over all pairs at once.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

__all__ = ["MOTION_NAME_MAPPING", "MOTION_CLASSES", "CLASS_RANGE", "MotionGT", "MotionPredictions",
           "evaluate_motion", "motion_gt_from_nusc", "motion_gt_from_cache", "motion_predictions_from",
           "ego_positions", "pair_errors"]

MOTION_NAME_MAPPING: Dict[str, str] = {
    "car": "car", "truck": "car", "construction_vehicle": "car", "bus": "car", "trailer": "car",
    "motorcycle": "car", "bicycle": "car", "pedestrian": "pedestrian", "traffic_cone": "barrier",
    "barrier": "barrier",
}
MOTION_CLASSES: Tuple[str, ...] = ("car", "pedestrian")
#: ``detection_cvpr_2019`` class ranges looked up with the merged names.
CLASS_RANGE: Dict[str, float] = {"car": 50.0, "pedestrian": 40.0, "barrier": 30.0}
MATCH_THRESHOLD = 2.0
MISS_THRESHOLD = 2.0
EPA_FDE_THRESHOLD = 2.0
SCORE_THRESHOLD = 0.2
MIN_RECALL = 0.1
HORIZON = 12
_REFERENCE = ("swc-17/SparseDrive@ec0225d: projects/mmdet3d_plugin/datasets/evaluation/motion/motion_utils.py, "
              "motion_eval_uniad.py; datasets/nuscenes_3d_dataset.py (format_motion_results, threshold 0.2)")


@dataclass
class MotionGT:
    """GT agents of the scored samples (flattened, in per-sample annotation order).

    Attributes:
        sample: (G,) index of the sample in the scored token list.
        name: (G,) merged class name (car / pedestrian / barrier).
        xy: (G, 2) box centre x, y in the global frame, m (used for matching and range).
        num_pts: (G,) lidar + radar points in the box.
        traj: (G, 12, 2) absolute future waypoints in the sample's LIDAR_TOP frame (zeros past ``valid``).
        valid: (G,) number of valid leading future steps (0..12).
    """

    sample: np.ndarray
    name: np.ndarray
    xy: np.ndarray
    num_pts: np.ndarray
    traj: np.ndarray
    valid: np.ndarray


@dataclass
class MotionPredictions:
    """Predicted agents (flattened).

    Attributes:
        sample: (P,) sample index; name: (P,) merged class name; score: (P,) detection score;
        xy: (P, 2) global box centre, m; traj: (P, K, 12, 2) absolute forecasts, LIDAR_TOP frame, m.
    """

    sample: np.ndarray
    name: np.ndarray
    score: np.ndarray
    xy: np.ndarray
    traj: np.ndarray


# ----------------------------------------------------------------------------------------- matching
def _greedy_match(p_sample: np.ndarray, p_xy: np.ndarray, order: np.ndarray, g_sample: np.ndarray,
                  g_xy: np.ndarray, dist_th: float,
                  accept: Optional[Callable[[np.ndarray, np.ndarray], np.ndarray]] = None) -> np.ndarray:
    """The devkit's greedy matching (nearest untaken GT, strict ``< dist_th``), vectorised over samples.

    Args:
        p_sample / p_xy: (P,) sample index and (P, 2) centres of the predictions.
        order: processing order (indices into the predictions); samples are independent, so the r-th prediction
            of every sample is processed in one vectorised step.
        g_sample / g_xy: (G,) and (G, 2) of the GT, in per-sample order (ties go to the earlier GT).
        accept: optional extra condition ``accept(pred_idx, gt_idx) -> bool`` on the nearest untaken GT.

    Returns:
        (P,) matched GT index, -1 for unmatched predictions.
    """
    match = np.full(len(p_sample), -1, dtype=np.int64)
    if len(order) == 0 or len(g_sample) == 0:
        return match
    n_samples = int(max(p_sample.max(), g_sample.max())) + 1
    g_order = np.argsort(g_sample, kind="stable")
    g_count = np.bincount(g_sample, minlength=n_samples)
    g_start = np.concatenate([[0], np.cumsum(g_count)[:-1]])
    table = np.full((n_samples, max(int(g_count.max()), 1)), -1, dtype=np.int64)
    g_pos = np.arange(len(g_sample)) - g_start[g_sample[g_order]]
    table[g_sample[g_order], g_pos] = g_order
    taken = np.zeros(table.shape, dtype=bool)

    ps = p_sample[order]
    by_sample = np.argsort(ps, kind="stable")
    p_count = np.bincount(ps, minlength=n_samples)
    rank = np.empty(len(order), dtype=np.int64)
    rank[by_sample] = np.arange(len(order)) - np.concatenate([[0], np.cumsum(p_count)[:-1]])[ps[by_sample]]
    for r in range(int(rank.max()) + 1):
        sel = order[rank == r]
        s = p_sample[sel]
        cand = table[s]
        d = np.linalg.norm(p_xy[sel, None, :] - g_xy[np.maximum(cand, 0)], axis=-1)
        d[(cand < 0) | taken[s]] = np.inf
        j = d.argmin(1)
        ok = d[np.arange(len(sel)), j] < dist_th
        if accept is not None and ok.any():
            ok[ok] = accept(sel[ok], cand[ok.nonzero()[0], j[ok]])
        taken[s[ok], j[ok]] = True
        match[sel[ok]] = cand[ok.nonzero()[0], j[ok]]
    return match


def pair_errors(pred_traj: np.ndarray, gt_traj: np.ndarray, valid: np.ndarray, miss_threshold: float = MISS_THRESHOLD
                ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """minADE, minFDE and miss flag of matched (prediction, GT) pairs, as ``prediction_metrics``.

    Args:
        pred_traj: (M, K, 12, 2) forecasts; gt_traj: (M, 12, 2) GT futures; valid: (M,) valid GT steps.

    Returns:
        (M,) minADE (m), (M,) minFDE (m) at the last valid step, (M,) bool miss (min_k max_t error > threshold);
        pairs with ``valid == 0`` give 0, 0, False.
    """
    m = len(valid)
    ade, fde, miss = np.zeros(m), np.zeros(m), np.zeros(m, dtype=bool)
    for n in np.unique(valid[valid > 0]):  # <= 12 groups, each computed like the reference on (K, n)
        i = np.nonzero(valid == n)[0]
        dist = np.linalg.norm(pred_traj[i, :, :n] - gt_traj[i, None, :n], axis=-1)  # (m_n, K, n)
        ade[i] = dist.mean(axis=2).min(axis=1)
        fde[i] = dist[:, :, -1].min(axis=1)
        miss[i] = dist.max(axis=2).min(axis=1) > miss_threshold
    return ade, fde, miss


def _final_fde(pred_traj: np.ndarray, gt_traj: np.ndarray, valid: np.ndarray, final_step: int = HORIZON
               ) -> np.ndarray:
    """``traj_fde``: min-over-modes error at step min(n, final_step); inf where the GT has no future."""
    out = np.full(len(valid), np.inf)
    idx = np.nonzero(valid > 0)[0]
    if len(idx):
        k = np.minimum(valid[idx], final_step) - 1
        err = gt_traj[idx, k][:, None, :] - pred_traj[idx, :, k]  # (n, K, 2)
        out[idx] = np.sqrt(np.sum(np.square(err), axis=-1)).min(axis=1)
    return out


class _CurveData:
    """The fields of the devkit's ``MotionMetricData`` that ``calc_tp`` reads."""

    def __init__(self, confidence: np.ndarray, **metrics: np.ndarray):
        self.confidence = confidence
        for k, v in metrics.items():
            setattr(self, k, v)

    @property
    def max_recall_ind(self) -> int:
        nonzero = np.nonzero(self.confidence)[0]
        return int(nonzero[-1]) if len(nonzero) else 0


def _class_metrics(gt: MotionGT, pred: MotionPredictions, g_idx: np.ndarray, p_idx: np.ndarray, dist_th: float,
                   miss_threshold: float, epa_fde_threshold: float, min_recall: float) -> Dict[str, float]:
    """The reference's ``accumulate`` + ``calc_tp`` for one class (boxes already filtered)."""
    from nuscenes.eval.common.utils import cummean
    from nuscenes.eval.detection.algo import calc_tp

    npos = len(g_idx)
    out = {"num_gts": int(npos), "num_preds": int(len(p_idx))}
    if npos == 0:  # the reference raises here
        return {**out, "EPA": float("nan"), "min_ade_err": float("nan"), "min_fde_err": float("nan"),
                "miss_rate_err": float("nan")}
    conf = pred.score[p_idx]
    # sorted((v, i) for i, v in enumerate(conf))[::-1]: descending score, ties by descending index
    order_local = np.lexsort((np.arange(len(p_idx)), conf))[::-1]
    order = p_idx[order_local]
    g_sample, g_xy = gt.sample[g_idx], gt.xy[g_idx]
    match = _greedy_match(pred.sample, pred.xy, order, g_sample, g_xy, dist_th)
    matched_sorted = match[order] >= 0
    n_fp = int((~matched_sorted).sum())

    def epa_accept(pi: np.ndarray, gj: np.ndarray) -> np.ndarray:
        g = g_idx[gj]
        return _final_fde(pred.traj[pi], gt.traj[g], gt.valid[g]) < epa_fde_threshold

    epa_match = _greedy_match(pred.sample, pred.xy, order, g_sample, g_xy, dist_th, accept=epa_accept)
    out["EPA"] = float((int((epa_match >= 0).sum()) - 0.5 * n_fp) / npos)
    if not matched_sorted.any():  # the reference raises here too; these are MotionMetricData.no_predictions()'s
        return {**out, "min_ade_err": 1.0, "min_fde_err": 1.0, "miss_rate_err": 1.0}

    pi = order[matched_sorted]
    g = g_idx[match[pi]]
    ade, fde, miss = pair_errors(pred.traj[pi], gt.traj[g], gt.valid[g], miss_threshold)
    tp = np.cumsum(matched_sorted.astype(int)).astype(float)
    rec = tp / float(npos)
    rec_interp = np.linspace(0, 1, 101)
    conf_sorted = pred.score[order]
    conf_i = np.interp(rec_interp, rec, conf_sorted, right=0)
    match_conf = pred.score[pi]
    curves = {key: np.interp(conf_i[::-1], match_conf[::-1], cummean(np.asarray(vals, dtype=float))[::-1])[::-1]
              for key, vals in (("min_ade_err", ade), ("min_fde_err", fde), ("miss_rate_err", miss))}
    md = _CurveData(conf_i, **curves)
    for key in curves:
        out[key] = float(calc_tp(md, min_recall, key))
    return out


def evaluate_motion(gt: MotionGT, pred: MotionPredictions, ego_xy: np.ndarray,
                    classes: Sequence[str] = MOTION_CLASSES, class_range: Mapping[str, float] = CLASS_RANGE,
                    dist_th: float = MATCH_THRESHOLD, miss_threshold: float = MISS_THRESHOLD,
                    epa_fde_threshold: float = EPA_FDE_THRESHOLD, min_recall: float = MIN_RECALL) -> Dict[str, Any]:
    """minADE / minFDE / MR / EPA per class under SparseDrive's motion protocol.

    Args:
        gt: GT agents (see :func:`motion_gt_from_nusc`); names already merged.
        pred: predicted agents with score >= the 0.2 threshold (see :func:`motion_predictions_from`).
        ego_xy: (S, 2) global x, y of each sample's ego pose (LIDAR_TOP sample data), for the range filter.
        classes / class_range / thresholds: the protocol's settings (defaults = the reference).

    Returns:
        ``{cls: {"EPA", "min_ade_err", "min_fde_err", "miss_rate_err", "num_gts", "num_preds"}}``, the reference's
        flat keys (``car_EPA``, ``pedestrian_min_ade_err``, ...) and ``protocol``.
    """
    ego_xy = np.asarray(ego_xy, dtype=np.float64).reshape(-1, 2)

    def in_range(sample: np.ndarray, xy: np.ndarray, name: np.ndarray) -> np.ndarray:
        dist = np.sqrt(np.sum((xy - ego_xy[sample]) ** 2, axis=1)) if len(xy) else np.zeros(0)
        limit = np.array([class_range.get(str(n), -np.inf) for n in name], dtype=np.float64)
        return dist < limit

    g_keep = in_range(gt.sample, gt.xy, gt.name) & (gt.num_pts != 0)
    p_keep = in_range(pred.sample, pred.xy, pred.name)
    out: Dict[str, Any] = {}
    for cls in classes:
        g_idx = np.nonzero(g_keep & (gt.name == cls))[0]
        p_idx = np.nonzero(p_keep & (pred.name == cls))[0]
        res = _class_metrics(gt, pred, g_idx, p_idx, dist_th, miss_threshold, epa_fde_threshold, min_recall)
        out[cls] = res
        for key in ("EPA", "min_ade_err", "min_fde_err", "miss_rate_err"):
            out[f"{cls}_{key}"] = res[key]
    out["protocol"] = {"name": "sparsedrive_motion", "version": "1.0", "reference": _REFERENCE,
                       "classes": list(classes), "class_range": dict(class_range), "match_threshold": dist_th,
                       "miss_threshold": miss_threshold, "epa_fde_threshold": epa_fde_threshold,
                       "min_recall": min_recall, "score_threshold": SCORE_THRESHOLD, "horizon": HORIZON,
                       "frame": "lidar (trajectories), global (matching)", "num_samples": int(len(ego_xy))}
    return out


# ----------------------------------------------------------------------------------------- adapters
def ego_positions(nusc: Any, sample_tokens: Sequence[str]) -> np.ndarray:
    """(S, 2) global x, y of the ego pose of each sample's LIDAR_TOP sample data (devkit ``add_center_dist``)."""
    out = np.zeros((len(sample_tokens), 2))
    for i, tok in enumerate(sample_tokens):
        sd = nusc.get("sample_data", nusc.get("sample", tok)["data"]["LIDAR_TOP"])
        out[i] = nusc.get("ego_pose", sd["ego_pose_token"])["translation"][:2]
    return out


def motion_gt_from_nusc(nusc: Any, sample_tokens: Sequence[str], seconds: float = 6.0) -> MotionGT:
    """GT agents and futures as the reference's ``load_gt(..., MotionBox, seconds=6)`` builds them."""
    from nuscenes.eval.common.utils import Quaternion
    from nuscenes.eval.detection.utils import category_to_detection_name
    from nuscenes.prediction import PredictHelper, convert_local_coords_to_global

    helper = PredictHelper(nusc)
    rows: List[Tuple[int, str, Sequence[float], int, np.ndarray]] = []
    for s, tok in enumerate(sample_tokens):
        sample = nusc.get("sample", tok)
        for ann_tok in sample["anns"]:
            ann = nusc.get("sample_annotation", ann_tok)
            name = MOTION_NAME_MAPPING.get(category_to_detection_name(ann["category_name"]))
            if name is None:
                continue
            local = helper.get_future_for_agent(ann["instance_token"], tok, seconds=seconds, in_agent_frame=True)
            if len(local):
                _, boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"], selected_anntokens=[ann_tok])
                fut = convert_local_coords_to_global(local, boxes[0].center,
                                                     Quaternion(matrix=boxes[0].rotation_matrix))
            else:
                fut = np.zeros((0, 2))
            rows.append((s, name, ann["translation"][:2], ann["num_lidar_pts"] + ann["num_radar_pts"], fut))
    g = len(rows)
    traj = np.zeros((g, HORIZON, 2))
    valid = np.zeros(g, dtype=np.int64)
    for i, row in enumerate(rows):
        fut = np.asarray(row[4], dtype=np.float64)[:HORIZON]
        traj[i, : len(fut)] = fut
        valid[i] = len(fut)
    return MotionGT(sample=np.array([r[0] for r in rows], dtype=np.int64),
                    name=np.array([r[1] for r in rows], dtype=object),
                    xy=np.array([r[2] for r in rows], dtype=np.float64).reshape(g, 2),
                    num_pts=np.array([r[3] for r in rows], dtype=np.int64), traj=traj, valid=valid)


def motion_gt_from_cache(cache: Any, sample_indices: Sequence[int]) -> MotionGT:
    """The same GT as :func:`motion_gt_from_nusc`, read from a GT cache (no devkit needed).

    Args:
        cache: a :class:`ddeval.data.gt_cache.GTCache` (format 2: agent global centres, radar points).
        sample_indices: cache rows of the scored samples; ``MotionGT.sample`` indexes this list.

    Returns:
        :class:`MotionGT` over the agents whose name maps to a motion class, in per-sample annotation order:
        global (x, y), lidar + radar points, lidar-frame futures (zeros past ``valid`` = leading mask count).
    """
    a = cache.arrays
    off = a["agent_offsets"]
    rows = [np.arange(off[i], off[i + 1]) for i in sample_indices]
    sample = np.repeat(np.arange(len(rows), dtype=np.int64), [len(r) for r in rows])
    rows = np.concatenate(rows).astype(np.int64) if rows else np.zeros(0, dtype=np.int64)
    merged = np.array([MOTION_NAME_MAPPING.get(str(n)) for n in a["agent_names"][rows]], dtype=object)
    keep = np.array([m is not None for m in merged], dtype=bool)
    rows, sample, merged = rows[keep], sample[keep], merged[keep]
    mask = a["agent_fut_mask"][rows][:, :HORIZON]
    valid = mask.sum(axis=1).astype(np.int64)
    traj = np.where(mask[..., None], a["agent_fut"][rows][:, :HORIZON], 0.0)
    return MotionGT(sample=sample, name=merged, xy=a["agent_global_xy"][rows].astype(np.float64),
                    num_pts=(a["agent_num_lidar_pts"][rows] + a["agent_num_radar_pts"][rows]).astype(np.int64),
                    traj=traj.astype(np.float64), valid=valid)


def motion_predictions_from(predictions: Any, sample_tokens: Sequence[str],
                            score_threshold: float = SCORE_THRESHOLD) -> MotionPredictions:
    """Predicted agents of a :class:`~ddeval.eval.predictions.Predictions` (``detection`` + ``motion``).

    Boxes with score < ``score_threshold`` are dropped (SparseDrive's ``motion_threshhold``); names are merged.
    Samples without ``motion`` contribute no agents.
    """
    parts: List[Tuple[int, Dict[str, Any], np.ndarray]] = []
    k = None
    for s, tok in enumerate(sample_tokens):
        r = predictions.results.get(tok)
        if r is None or r.motion_trajectories is None:
            continue
        k = r.motion_trajectories.shape[1] if k is None else k
        if r.motion_trajectories.shape[1] != k:
            from ddeval.errors import InputError

            raise InputError(f"results[{tok!r}].motion.trajectories", f"{k} modes like the other samples",
                             f"{r.motion_trajectories.shape[1]} modes")
        for box, traj in zip(r.detection, r.motion_trajectories):
            if box["detection_score"] >= score_threshold:
                parts.append((s, box, traj))
    p = len(parts)
    return MotionPredictions(
        sample=np.array([x[0] for x in parts], dtype=np.int64),
        name=np.array([MOTION_NAME_MAPPING[x[1]["detection_name"]] for x in parts], dtype=object),
        score=np.array([x[1]["detection_score"] for x in parts], dtype=np.float64),
        xy=np.array([x[1]["translation"][:2] for x in parts], dtype=np.float64).reshape(p, 2),
        traj=np.stack([x[2] for x in parts]) if parts else np.zeros((0, k or 6, HORIZON, 2)))
