"""Multi-mode planning metrics: min-over-K L2 and DiffusionDrive's mode diversity score D (paper Eq. 1)."""
from __future__ import annotations

from typing import Dict, Optional

import numpy as np
import shapely

from ddeval.errors import InputError

#: Half of the ego width (1.85 m): the trajectory "area" is its polyline buffered by this radius.
HALF_EGO_WIDTH = 1.85 / 2


def trajectory_areas(trajs: np.ndarray, radius: float = HALF_EGO_WIDTH) -> np.ndarray:
    """Shapely polygons of trajectories: the polyline origin -> waypoints buffered by ``radius`` (round caps).

    Args:
        trajs: (..., T, 2) absolute waypoints, lidar frame, metres. The origin (0, 0) is prepended.
        radius: buffer radius in metres.

    Returns:
        (...) object array of shapely Polygons.
    """
    trajs = np.asarray(trajs, dtype=np.float64)
    lead = trajs.shape[:-2]
    flat = trajs.reshape(-1, trajs.shape[-2], 2)
    pts = np.concatenate([np.zeros((len(flat), 1, 2)), flat], axis=1)
    lines = shapely.linestrings(pts)
    return shapely.buffer(lines, radius).reshape(lead)


def mode_diversity(candidates: np.ndarray, radius: float = HALF_EGO_WIDTH) -> np.ndarray:
    """Mode diversity D = 1 - mean_i Area(tau_i ∩ U) / Area(tau_i ∪ U), U = union of the K modes (Eq. 1).

    The paper's N is every sampled mode (all K candidates, whatever their score). Since every tau_i lies inside U
    this is 1 - mean_i Area(tau_i) / Area(U). The paper does not say what a trajectory's area is; here it is its
    polyline (origin first) buffered by half the ego width (:func:`trajectory_areas`), so a standing ego's modes
    are one disc (D = 0) and one mode alone gives D = 0 (the paper's single-mode Transfuser: 0 %). Floating-point
    unions can exceed a member's area by ~1e-16; D is clipped to [0, 1].

    Args:
        candidates: (N, K, T, 2) multi-mode predictions, lidar frame, K >= 1, finite.
        radius: buffer radius in metres (> 0).

    Returns:
        (N,) float64 scores in [0, 1); 0 when all modes coincide.
    """
    candidates = np.asarray(candidates, dtype=np.float64)
    if candidates.ndim != 4 or candidates.shape[-1] != 2:
        raise InputError("mode_diversity candidates", "shape (N, K, T, 2)", f"shape {candidates.shape}")
    if candidates.shape[1] == 0:
        raise InputError("mode_diversity candidates", "at least one mode (K >= 1)", f"shape {candidates.shape}")
    if not np.isfinite(candidates).all():
        raise InputError("mode_diversity candidates", "finite waypoints", "NaN or infinite values")
    if not radius > 0:
        raise InputError("mode_diversity radius", "a positive buffer radius in metres", repr(radius))
    if candidates.shape[0] == 0:
        return np.zeros(0)
    polys = trajectory_areas(candidates, radius)  # (N, K)
    union = shapely.union_all(polys, axis=1)  # (N,)
    ratio = shapely.area(polys) / shapely.area(union)[:, None]
    return np.clip(1.0 - ratio.mean(axis=1), 0.0, 1.0)


def min_over_k_l2(candidates: np.ndarray, gt_traj: np.ndarray, gt_mask: Optional[np.ndarray] = None
                  ) -> Dict[str, np.ndarray]:
    """Per-step L2 of the mode with the smallest masked ADE (minADE_K selection) and the per-step minimum.

    Args:
        candidates: (N, K, T, 2) modes; gt_traj: (N, T, 2); gt_mask: optional (N, T) 0/1.

    Returns:
        ``{"best_mode": (N,), "L2_best_mode": (N, T), "L2_min_per_step": (N, T), "minADE": (N,), "minFDE": (N,)}``
        (masked steps give 0 error).
    """
    cand = np.asarray(candidates, dtype=np.float64)
    gt = np.asarray(gt_traj, dtype=np.float64)
    if cand.ndim != 4 or gt.shape != (cand.shape[0],) + cand.shape[2:]:
        raise InputError("min_over_k_l2 candidates / gt", "shapes (N, K, T, 2) and (N, T, 2)",
                         f"{cand.shape} and {gt.shape}")
    mask = np.ones(gt.shape[:2]) if gt_mask is None else np.asarray(gt_mask, dtype=np.float64)
    err = np.linalg.norm(cand - gt[:, None], axis=-1) * mask[:, None]  # (N, K, T)
    ade = err.sum(-1) / np.maximum(mask.sum(-1), 1)[:, None]
    best = ade.argmin(axis=1) if len(cand) else np.zeros(0, dtype=int)
    best_err = np.take_along_axis(err, best[:, None, None], axis=1)[:, 0] if len(cand) else err[:, 0]
    return {"best_mode": best, "L2_best_mode": best_err, "L2_min_per_step": err.min(axis=1) if len(cand) else
            err[:, 0], "minADE": ade.min(axis=1) if len(cand) else ade[:, 0], "minFDE": err[..., -1].min(axis=1)
            if len(cand) else err[:, 0, -1]}
