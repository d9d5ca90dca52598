"""Open-loop planning metrics (L2, collision, road-boundary intersection) under every published nuScenes protocol.

``evaluate_planning`` reproduces, on the same inputs, the numbers of the reference implementation that the protocol
card describes (``ddeval.metrics.protocols``): its sample selection, per-step accumulators (including their float32
arithmetic), collision test and aggregation. Every behaviour is read from the card's fields, so a card is the whole
definition of its protocol. It never modifies its inputs and has no Python loop over boxes.

Frames: trajectories and boxes are in the current LIDAR_TOP frame (x right, y forward, metres); waypoints are
absolute, T = 6 steps of 0.5 s. Ego-frame cards (``bevplanner``) map them into the ego (rear-axle) frame, with each
sample's LIDAR_TOP calibration when ``lidar2ego=`` is given (``ddeval score`` passes the GT cache's), else the
nominal one. See ``docs/conventions.md`` for every protocol's quirks. The work is split over
``planning_geometry`` (ego / box geometry, frames, footprints), ``planning_grid`` (rasters and grid tests) and
``planning_results`` (accumulation, :class:`PlanningResult`).
"""
from __future__ import annotations

from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np
import torch

from ddeval.errors import InputError
from ddeval.metrics.planning_geometry import (BOUNDARY_FRAMES, box_collisions, box_corners_bev, boxes_to_ego,
                                              check_input, check_lidar2ego, FlatBoxes, flatten_boxes, lidar_to_grid_xy,
                                              sparsedrive_yaw)
from ddeval.metrics.planning_grid import (boundary_segments, flags_from_grids, rasterise_boundaries,
                                          rasterise_obstacles, window_flags)
from ddeval.metrics.planning_results import PlanningResult, aggregate, breakdown, l2_errors, per_sample_frame
from ddeval.metrics.protocols import PROTOCOLS, PlanningProtocol, get_protocol, select_obstacles

__all__ = ["evaluate_planning", "evaluate_l2", "PROTOCOLS", "PlanningResult", "select_obstacles", "sparsedrive_yaw",
           "box_corners_bev", "rasterise_obstacles", "rasterise_boundaries", "FlatBoxes"]

# earlier private names, kept importable
_boxes_to_ego = boxes_to_ego
_lidar_to_grid_xy = lidar_to_grid_xy


# ----------------------------------------------------------------------------------------------- inputs
def _as_tensor(x: Any) -> torch.Tensor:
    """Copy of ``x`` as a CPU tensor, keeping float32 / float64 (other dtypes become float64)."""
    t = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x).detach().cpu().clone()
    if t.dtype not in (torch.float32, torch.float64):
        t = t.to(torch.float64)
    return t


def _commands_index(commands: Any, n: int) -> np.ndarray:
    """(N,) int in {0: right, 1: left, 2: straight} from an index vector or (N, 3) one-hot."""
    c = np.asarray(commands.detach().cpu() if isinstance(commands, torch.Tensor) else commands)
    if c.ndim == 2:
        check_input(c.shape == (n, 3), "commands", f"(N,) or one-hot (N, 3) [right, left, straight], N={n}", c.shape)
        return c.argmax(1)
    check_input(c.shape == (n,), "commands", f"(N,) ints 0=right 1=left 2=straight, N={n}", c.shape)
    return c.astype(int)


def _sample_keep(card: PlanningProtocol, mask: torch.Tensor) -> np.ndarray:
    """(N,) bool: the samples the card's ``sample_rule`` evaluates ("all", or "full_mask": all T steps valid)."""
    if card.sample_rule == "all":
        return np.ones(len(mask), dtype=bool)
    if card.sample_rule == "full_mask":
        return (mask.numpy() != 0).all(1)
    raise InputError(f"planning protocol card {card.name!r}: sample_rule", '"all" or "full_mask"',
                     repr(card.sample_rule))


# ------------------------------------------------------------------------------------------ collisions
def _collisions(card: PlanningProtocol, pred: torch.Tensor, gt: torch.Tensor, boxes_flat: Tuple,
                occ: Optional[np.ndarray], boundary: Optional[np.ndarray]) -> Dict[str, np.ndarray]:
    """Per-sample per-step flags: pred hit ``col``, ``gt_col``, ``obj_col``, ``obj_box_col`` (+ boundary).

    ``pred`` / ``gt`` (N, T, 2) are lidar-frame for ``box_polygon`` and in the protocol frame for the grids.
    """
    t = pred.shape[1]
    if card.collision_test == "box_polygon":
        boxes, si, ti = boxes_flat
        owner = si * t + ti
        g = box_collisions(gt, boxes, owner, card)
        c = box_collisions(pred, boxes, owner, card)
        return {"col": c, "gt_col": g, "obj_col": g, "obj_box_col": c & ~g}
    return flags_from_grids(pred, gt, occ, boundary, card)


def _trajectories(card: PlanningProtocol, pred_traj: Any, gt_traj: Any, gt_mask: Any
                  ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(pred, gt, mask) as tensors, checked: (N, horizon, 2) plans and GT, (N, horizon) mask (a copy)."""
    pred, gt = _as_tensor(pred_traj), _as_tensor(gt_traj)
    check_input(pred.ndim == 3 and pred.shape[1:] == (card.horizon, 2), "pred_traj", f"(N, {card.horizon}, 2)",
                tuple(pred.shape))
    n = pred.shape[0]
    check_input(tuple(gt.shape) == tuple(pred.shape), "gt_traj", f"{tuple(pred.shape)} (same as pred_traj)",
                tuple(gt.shape))
    mask = torch.as_tensor(np.asarray(gt_mask) if not isinstance(gt_mask, torch.Tensor) else gt_mask).clone()
    check_input(tuple(mask.shape) == (n, card.horizon), "gt_mask", f"({n}, {card.horizon})", tuple(mask.shape))
    return pred, gt, mask


def evaluate_planning(pred_traj: Any, gt_traj: Any, gt_mask: Any, future_boxes: Optional[Sequence] = None,
                      protocol: "str | PlanningProtocol" = "sparsedrive", occupancy: Optional[Any] = None,
                      tokens: Optional[Sequence[str]] = None, commands: Optional[Any] = None,
                      boundaries: Optional[Sequence[Sequence[Any]]] = None,
                      stationary_threshold: float = 1.0, lidar2ego: Optional[Any] = None,
                      boundaries_frame: str = "lidar") -> PlanningResult:
    """L2 and collision rates of planned trajectories under one published protocol.

    Args:
        pred_traj: (N, T, 2) predicted absolute waypoints, lidar frame (x right, y forward), metres; numpy or torch,
            float32 or float64 (arithmetic follows the reference in that dtype).
        gt_traj: (N, T, 2) GT waypoints, same frame.
        gt_mask: (N, T) 0/1 validity of the GT steps.
        future_boxes: N lists of T arrays (M, 7) [x, y, z, l, w, h, yaw] (lidar frame, l along yaw), or the same
            boxes as one :class:`FlatBoxes`; every box is an obstacle (apply :func:`select_obstacles` first). Needed
            unless ``occupancy`` is given (grid protocols).
        protocol: a name from ``PROTOCOLS`` or a card (resolved once, here).
        occupancy: optional (N, T, H, W) grids in the protocol's layout (nonzero = occupied), replacing
            rasterisation of ``future_boxes``.
        tokens: optional N sample tokens for ``per_sample``.
        commands: optional (N,) command index or (N, 3) one-hot [right, left, straight] for the per-command breakdown.
        boundaries: optional N lists of (P, 2) GT road-boundary polylines for BEV-Planner's road-boundary
            intersection (``obj_box_col_plus``), in the frame named by ``boundaries_frame``.
        stationary_threshold: a sample is "stationary" when its GT displacement at the last step is below this (m).
        lidar2ego: optional (N, 4, 4) float64 LIDAR_TOP -> ego transforms, one per sample (GT cache
            ``lidar2ego_*``), used by ego-frame cards (``bevplanner``) only (the other protocols are lidar-frame and
            ignore it): waypoints (pred and GT) p_e = (R[:2, :2]^T)^-1 p (lidar displacements in ego axes), boxes
            R c + t with the heading mapped alike (the yaw column read as the box's BEV heading in the lidar frame,
            GT cache ``fut_box_heading``), lidar-frame boundaries Rot(heading) p + t_xy. None: the nominal
            calibration, an exact -90 degree rotation and the lidar 0.985793 m ahead of the rear axle.
        boundaries_frame: "lidar" (2-D lidar frame, like ``map_annos``) or "ego" (BEV-Planner's own ego-frame
            boundary points, GT cache ``bevplanner_boundary_*``; drawn as given, float32 cell arithmetic).

    Returns:
        A :class:`PlanningResult`. N = 0 (or every sample skipped) gives ``num_samples = 0`` and NaN rates.

    Raises:
        InputError: a shape mismatch (the message gives the expected and received shapes), an unknown protocol,
            a card value this code does not implement, a bad ``lidar2ego`` (shape, non-finite, not rigid) or
            ``boundaries_frame``.
    """
    card = get_protocol(protocol)
    pred, gt, mask = _trajectories(card, pred_traj, gt_traj, gt_mask)
    n = pred.shape[0]
    if tokens is not None:
        check_input(len(tokens) == n, "tokens", f"{n} tokens", len(tokens))
    cmd = _commands_index(commands, n) if commands is not None else None
    l2e = check_lidar2ego(lidar2ego, n)
    if boundaries_frame not in BOUNDARY_FRAMES:
        raise InputError("evaluate_planning: boundaries_frame", f"one of {list(BOUNDARY_FRAMES)}",
                         repr(boundaries_frame))

    keep = _sample_keep(card, mask)
    idx = np.nonzero(keep)[0]
    l2e_sel = None if l2e is None else l2e[idx]
    occ = boxes_flat = bnd = None
    if card.collision_test not in ("box_polygon", "grid_footprint"):
        raise InputError(f"planning protocol card {card.name!r}: collision_test", '"box_polygon" or '
                         '"grid_footprint"', repr(card.collision_test))
    if occupancy is None or card.collision_test == "box_polygon":
        check_input(future_boxes is not None, "future_boxes", "N lists of T (M, 7) arrays"
                    + (" (or occupancy=)" if card.collision_test == "grid_footprint" else ""), None)
        boxes, si, ti = flatten_boxes(future_boxes, n, card.horizon)
        sel = keep[si]
        boxes_flat = (boxes[sel], (np.cumsum(keep) - 1)[si[sel]], ti[sel])
    if card.collision_test == "grid_footprint":
        if boundaries is not None:
            check_input(len(boundaries) == n, "boundaries", f"{n} lists of (P, 2) polylines", len(boundaries))
            selected = [boundaries[i] for i in idx]
        if occupancy is not None:  # the caller's whole grids: look the cells up in them
            o = occupancy.detach().cpu().numpy() if isinstance(occupancy, torch.Tensor) else np.asarray(occupancy)
            size = card.grid_size
            check_input(o.shape == (n, card.horizon, size, size), "occupancy",
                        f"({n}, {card.horizon}, {size}, {size})", o.shape)
            occ = o[idx] != 0
            if boundaries is not None:
                bnd = rasterise_boundaries(selected, card, l2e_sel, boundaries_frame)
        elif boundaries is not None:  # windowed route: the boundary raster as cell segments
            bnd = boundary_segments(selected, card, l2e_sel if boundaries_frame == "lidar" else None,
                                    boundaries_frame)

    # the grid protocols' own frame (BEV-Planner: ego axes, where it also computes L2; the nominal map is a pure
    # rotation, a per-sample one stretches distances by at most ~3e-4 through the LIDAR_TOP tilt)
    p_sel, g_sel = pred[idx], gt[idx]
    if card.collision_test == "grid_footprint":
        p_sel, g_sel = lidar_to_grid_xy(p_sel, card, l2e_sel), lidar_to_grid_xy(g_sel, card, l2e_sel)
    err = l2_errors(p_sel, g_sel, mask[idx], card)
    if card.collision_test == "grid_footprint" and occ is None:
        flags = window_flags(p_sel, g_sel, *boxes_flat, card, mask.numpy()[idx], l2e_sel, bnd)
    else:
        flags = _collisions(card, p_sel, g_sel, boxes_flat, occ, bnd)
    per_step, native = aggregate(card, err, flags)
    report_flags = {k: v for k, v in flags.items() if k in per_step}
    result = PlanningResult(card, len(idx), n - len(idx), per_step,
                            per_sample_frame(n, card, keep, err, flags, tokens, cmd), native, report_flags)
    result.breakdown = breakdown(card, err, flags, gt[idx].numpy(), None if cmd is None else cmd[idx],
                                 stationary_threshold)
    return result


def evaluate_l2(pred_traj: Any, gt_traj: Any, gt_mask: Any, protocol: "str | PlanningProtocol" = "sparsedrive",
                lidar2ego: Optional[Any] = None) -> Dict[str, Any]:
    """The L2 part of :func:`evaluate_planning` alone (no obstacles): the card's sample rule, frame, masking,
    accumulator and convention, the same numbers as ``evaluate_planning(...).table()["L2"]`` on the same inputs.

    Args:
        pred_traj / gt_traj: (N, T, 2) lidar frame, metres; gt_mask: (N, T) 0/1; protocol: a name or a card;
            lidar2ego: optional (N, 4, 4), read by ego-frame cards only (see :func:`evaluate_planning`).

    Returns:
        ``{"table": [1 s, 2 s, 3 s, avg], "per_step": (T,) float64, "num_samples", "num_skipped",
        "evaluated": (N,) bool}``.
    """
    card = get_protocol(protocol)
    pred, gt, mask = _trajectories(card, pred_traj, gt_traj, gt_mask)
    l2e = check_lidar2ego(lidar2ego, len(pred))
    keep = _sample_keep(card, mask)
    idx = np.nonzero(keep)[0]
    p_sel, g_sel = pred[idx], gt[idx]
    if card.collision_test == "grid_footprint":
        l2e_sel = None if l2e is None else l2e[idx]
        p_sel, g_sel = lidar_to_grid_xy(p_sel, card, l2e_sel), lidar_to_grid_xy(g_sel, card, l2e_sel)
    per_step, native = aggregate(card, l2_errors(p_sel, g_sel, mask[idx], card), {})
    return {"table": [float(v) for v in native["L2"]], "per_step": np.asarray(per_step["L2"], dtype=np.float64),
            "num_samples": int(len(idx)), "num_skipped": int(len(pred) - len(idx)), "evaluated": keep}
