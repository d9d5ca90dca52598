"""Grid protocols: obstacle and road-boundary rasters in each reference's label code, and the footprint / point tests.

Two routes give the same cells: :func:`rasterise_obstacles` / :func:`rasterise_boundaries` build whole (N, T, H, W)
grids (used when a caller passes ``occupancy=``, and by the tests), while :func:`grid_flags` evaluates the
collision and boundary tests from windows of the rasters around each footprint only, in chunks of samples
(:mod:`ddeval.metrics.raster`'s windowed fill), so that memory does not grow with the number of samples.
Grid layout: rows / columns as the card's ``grid_axes`` say, ``grid_size`` cells of ``grid_res`` m per side.
"""
from __future__ import annotations

from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np
import torch

from ddeval.errors import InputError
from ddeval.metrics.planning_geometry import (BOUNDARY_FRAMES, box_corners_bev, boxes_to_ego, card_error,
                                              check_lidar2ego, FlatBoxes, flatten_boxes, footprint_indices, grid_axes,
                                              nominal_lidar_to_ego, point_indices, points_to_ego)
from ddeval.metrics.protocols import PlanningProtocol, get_protocol
from ddeval.metrics.raster import cells_covered, draw_lines, fill_quads, query_windows


# ------------------------------------------------------------------------------------------- label code
def box_centre_cells(boxes: np.ndarray, card: PlanningProtocol, lidar2ego: Optional[np.ndarray] = None
                     ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where boxes can paint, cheaply: centre (row, col) in fractional cells of the card's grid and a radius in
    cells that bounds the distance from it to every vertex :func:`box_vertices` gives (half-diagonal + 2 cells for
    the rounding). -> 3 x (B,) float64."""
    bx, res = -card.grid_bound + card.grid_res / 2, card.grid_res
    (ra, rs), (ca, cs) = grid_axes(card)
    centre = np.asarray(boxes[:, :3], dtype=np.float64)
    if card.ego_frame:
        if lidar2ego is not None:
            xy = (np.einsum("bij,bj->bi", lidar2ego[:, :3, :3], centre) + lidar2ego[:, :3, 3])[:, :2]
        else:
            xy = nominal_lidar_to_ego(centre[:, :2], card)
    else:
        xy = centre[:, :2] + np.array([0.0, card.obstacle_forward_shift])
    radius = 0.5 * np.hypot(boxes[:, 3].astype(np.float64), boxes[:, 4].astype(np.float64)) / res + 2.0
    return (rs * xy[:, ra] - bx) / res, (cs * xy[:, ca] - bx) / res, radius


def box_vertices(boxes: np.ndarray, card: PlanningProtocol, lidar2ego: Optional[np.ndarray] = None) -> np.ndarray:
    """Integer OpenCV vertices (x = col, y = row) of the obstacle boxes under the card's label code. -> (B, 4, 2).

    ``label_rounding``: "round" = round((s v - bx + res/2) / res) in float64 (ST-P3, VAD, UniAD), on the lidar-frame
    corners shifted forward by ``obstacle_forward_shift``; "trunc" = int((s v - bx) / res) with float32 constants on
    the ego-frame corners (BEV-Planner). ``lidar2ego`` (B, 4, 4): each box's LIDAR_TOP -> ego transform
    (ego-frame cards only; None = nominal calibration).
    """
    bx = -card.grid_bound + card.grid_res / 2
    res = card.grid_res
    (ra, rs), (ca, cs) = grid_axes(card)
    if card.ego_frame:
        if lidar2ego is not None:  # per-sample calibration
            corners = box_corners_bev(boxes_to_ego(boxes, lidar2ego))
        else:
            corners = nominal_lidar_to_ego(box_corners_bev(boxes.astype(np.float64)), card)
    else:
        corners = box_corners_bev(boxes.astype(np.float64))  # lidar frame
        corners[..., 1] += card.obstacle_forward_shift  # lidar -> grid origin (forward)
    if card.label_rounding == "trunc":  # int((v - bx) / dx) with float32 constants
        bx32, dx32 = float(np.float32(bx)), float(np.float32(res))
        row = np.trunc((rs * corners[..., ra] - bx32) / dx32)
        col = np.trunc((cs * corners[..., ca] - bx32) / dx32)
    elif card.label_rounding == "round":
        row = np.round((rs * corners[..., ra] - bx + res / 2) / res)
        col = np.round((cs * corners[..., ca] - bx + res / 2) / res)
    else:
        raise card_error(card, "label_rounding", '"round" or "trunc"')
    return np.stack([col, row], axis=-1).astype(np.int64)


def boundary_segments(boundaries: Sequence[Sequence[Any]], card: PlanningProtocol,
                      lidar2ego: Optional[np.ndarray], boundaries_frame: str
                      ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Road-boundary polylines -> cell segments (p0 (E, 2), p1 (E, 2) as (x = col, y = row), owner sample (E,)).

    Cells: clip((p - bx) / res, 0, size - 1) truncated (BEV-Planner); "ego"-frame points in float32 arithmetic.
    """
    size = card.grid_size
    (ra, _), (ca, _) = grid_axes(card)
    bx32, dx32 = float(np.float32(-card.grid_bound + card.grid_res / 2)), float(np.float32(card.grid_res))
    p0s, p1s, owner = [], [], []
    for i, lines in enumerate(boundaries):
        for line in lines:
            if boundaries_frame == "ego":
                pts = np.asarray(line, dtype=np.float32).reshape(-1, 2)
                cells = np.clip((pts - np.float32(bx32)) / np.float32(dx32), 0, size - 1).astype(np.int64)
            else:
                pts = np.asarray(line, dtype=np.float64).reshape(-1, 2)
                ego = nominal_lidar_to_ego(pts, card) if lidar2ego is None else points_to_ego(pts, lidar2ego[i])
                cells = np.clip((ego - bx32) / dx32, 0, size - 1).astype(np.int64)
            cells = cells[:, [ca, ra]]  # (x = col, y = row)
            p0s.append(cells[:-1])
            p1s.append(cells[1:])
            owner.append(np.full(len(cells) - 1, i))
    if not p0s:
        return np.zeros((0, 2), np.int64), np.zeros((0, 2), np.int64), np.zeros(0, np.int64)
    return np.concatenate(p0s), np.concatenate(p1s), np.concatenate(owner).astype(np.int64)


# ------------------------------------------------------------------------------------------ full grids
def rasterise_obstacles(future_boxes: "Sequence[Sequence[Any]] | FlatBoxes", protocol: "str | PlanningProtocol",
                        gt_mask: Optional[np.ndarray] = None, lidar2ego: Optional[Any] = None) -> np.ndarray:
    """Occupancy grids of obstacle boxes in the protocol's own layout and label code. -> (N, T, H, W) bool.

    Every box is drawn as the reference draws it (one ``cv2.fillPoly`` per box; emulated, vectorised). Under
    ``masked_step_occupancy="ignore_frame"`` (UniAD) a step whose GT mask is 0 becomes a fully occupied "ignore"
    frame (UniAD fills it with 255). ``lidar2ego`` (N, 4, 4): per-sample LIDAR_TOP -> ego transforms for ego-frame
    cards (``bevplanner``; None = the nominal calibration); other protocols ignore it.
    """
    card = get_protocol(protocol)
    n = future_boxes.num_samples if isinstance(future_boxes, FlatBoxes) else len(future_boxes)
    boxes, si, ti = flatten_boxes(future_boxes, n, card.horizon)
    return occupancy_grids(boxes, si, ti, n, card, gt_mask, check_lidar2ego(lidar2ego, n))


def occupancy_grids(boxes: np.ndarray, si: np.ndarray, ti: np.ndarray, n: int, card: PlanningProtocol,
                    gt_mask: Optional[np.ndarray] = None, lidar2ego: Optional[np.ndarray] = None) -> np.ndarray:
    """:func:`rasterise_obstacles` on flat boxes (B, 7) with their sample (B,) and step (B,). -> (N, T, H, W)."""
    t = card.horizon
    size = card.grid_size
    use = lidar2ego is not None and card.ego_frame
    verts = box_vertices(boxes, card, lidar2ego[si] if use else None)
    occ = np.zeros((n, t, size, size), dtype=bool)
    chunk = max(1, (4_000_000 // (size * size)) // t)  # samples per chunk: bounded scratch memory
    for lo in range(0, n, chunk):  # memory chunking only; each chunk is one vectorised call
        sel = (si >= lo) & (si < lo + chunk)
        m = min(chunk, n - lo)
        occ[lo:lo + m] = fill_quads((m * t, size, size), (si[sel] - lo) * t + ti[sel], verts[sel]).reshape(
            m, t, size, size)
    _ignore_masked(card, occ, gt_mask)
    return occ


def _ignore_masked(card: PlanningProtocol, occ: np.ndarray, gt_mask: Optional[np.ndarray]) -> None:
    """``masked_step_occupancy``: "ignore_frame" fills the (N, T, ...) grids of masked steps; "none" leaves them."""
    if card.masked_step_occupancy == "ignore_frame":
        if gt_mask is not None:
            occ[np.asarray(gt_mask) == 0] = True
    elif card.masked_step_occupancy != "none":
        raise card_error(card, "masked_step_occupancy", '"none" or "ignore_frame"')


def rasterise_boundaries(boundaries: Sequence[Sequence[Any]], protocol: "str | PlanningProtocol" = "bevplanner",
                         lidar2ego: Optional[Any] = None, boundaries_frame: str = "lidar") -> np.ndarray:
    """BEV-Planner's road-boundary raster: polylines -> cells (clip, truncate), ``cv2.line`` width 1. -> (N, H, W).

    Args:
        boundaries: N lists of (P, 2) polylines, metres.
        protocol: the card (``bevplanner``).
        lidar2ego: (N, 4, 4) per-sample LIDAR_TOP -> ego transforms for lidar-frame polylines (None = nominal:
            (x_e, y_e) = (y + 0.985793, -x)); per sample p_e = Rot(heading) p + t_xy.
        boundaries_frame: "lidar" (2-D lidar frame, as ``map_annos``) or "ego": BEV-Planner's own ego-frame
            points (GT cache ``bevplanner_boundary_*``), rasterised as the reference does, in float32:
            int(clip((float32(p) - bx) / dx, 0, 999)).
    """
    card = get_protocol(protocol)
    if boundaries_frame not in BOUNDARY_FRAMES:
        raise InputError("boundaries_frame", f"one of {list(BOUNDARY_FRAMES)}", repr(boundaries_frame))
    l2e = check_lidar2ego(lidar2ego, len(boundaries)) if boundaries_frame == "lidar" else None
    size = card.grid_size
    p0, p1, owner = boundary_segments(boundaries, card, l2e, boundaries_frame)
    return draw_lines((len(boundaries), size, size), owner, p0, p1)


def grid_lookup(occ: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """occ (N, T, H, W) at (N, T, ...) indices -> (N, T, ...) bool."""
    n, t = occ.shape[:2]
    ni = np.arange(n).reshape((n,) + (1,) * (rows.ndim - 1))
    tj = np.arange(t).reshape((1, t) + (1,) * (rows.ndim - 2))
    return occ[ni, tj, rows, cols]


def grid_collisions(traj: torch.Tensor, occ: np.ndarray, card: PlanningProtocol
                    ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Footprint collision (N, T), point value (N, T) and point in-grid flag (N, T) on whole grids."""
    r, c = footprint_indices(traj, card)
    foot = grid_lookup(occ, r, c).any(axis=-1)
    pr, pc = point_indices(traj, card)
    size = card.grid_size
    inside = (pr >= 0) & (pr < size) & (pc >= 0) & (pc < size)
    point = grid_lookup(occ, np.clip(pr, 0, size - 1), np.clip(pc, 0, size - 1)) & inside
    return foot, point, inside


def flags_from_grids(pred: torch.Tensor, gt: torch.Tensor, occ: np.ndarray, boundary: Optional[np.ndarray],
                     card: PlanningProtocol) -> Dict[str, np.ndarray]:
    """Per-sample per-step flags from whole grids: ``col``, ``gt_col``, ``obj_col``, ``obj_box_col`` (+ boundary)."""
    n, t, _ = pred.shape
    g, _, _ = grid_collisions(gt, occ, card)
    c, point, _ = grid_collisions(pred, occ, card)
    out = {"col": c, "gt_col": g, "obj_col": point & ~g, "obj_box_col": c & ~g}
    if boundary is not None:
        bnd = np.broadcast_to(boundary[:, None], (n, t) + boundary.shape[1:])
        gb, _, _ = grid_collisions(gt, bnd, card)
        cb, pb, _ = grid_collisions(pred, bnd, card)
        out["obj_box_col_plus"] = cb & ~gb
        out["obj_col_plus"] = pb & ~gb
    return out


# ------------------------------------------------------------------------------- windowed, chunked route
#: Samples per chunk of the windowed route (scratch memory is proportional to it, not to N).
CHUNK_SAMPLES = 256


def _cells(cells: Tuple[np.ndarray, np.ndarray]) -> Tuple[np.ndarray, np.ndarray, tuple]:
    """(row, col) arrays (m, T[, K]) -> (m * T, K) int64 query cells and their windows (:func:`query_windows`)."""
    r, c = cells
    k = r.shape[2] if r.ndim == 3 else 1
    r, c = r.reshape(-1, k).astype(np.int64), c.reshape(-1, k).astype(np.int64)
    return r, c, query_windows(r, c)


def _clipped_points(traj: torch.Tensor, card: PlanningProtocol) -> Tuple[np.ndarray, np.ndarray]:
    """Centre-point cells clipped onto the grid (the lookup; the in-grid test is separate). -> 2 x (m, T)."""
    pr, pc = point_indices(traj, card)
    return np.clip(pr, 0, card.grid_size - 1), np.clip(pc, 0, card.grid_size - 1)


def _near_windows(boxes: np.ndarray, slot: np.ndarray, queries: Sequence[tuple],
                  card: PlanningProtocol, lidar2ego: Optional[np.ndarray]) -> np.ndarray:
    """(B,) bool: boxes whose cells may reach the window (cell bounding box) of any query of their slot; a
    conservative filter (:func:`box_centre_cells`) so that only those boxes are rasterised."""
    row, col, rad = box_centre_cells(boxes, card, lidar2ego)
    near = np.zeros(len(boxes), dtype=bool)
    for _, _, (r0, c0, hh, ww) in queries:  # one query (window) per slot
        r0, c0 = r0[slot], c0[slot]
        near |= (row + rad >= r0) & (row - rad <= r0 + hh - 1) & (col + rad >= c0) & (col - rad <= c0 + ww - 1)
    return near


def _tests(cells: Sequence[tuple], inside: np.ndarray, shape: Tuple[int, int], covered
           ) -> Tuple[np.ndarray, np.ndarray]:
    """Footprint hit (m, T) and in-grid centre-point value (m, T) from the footprint and point query cells
    (:func:`_cells`), given ``covered(rows, cols, windows)`` that answers cell queries keyed per slot."""
    foot, point = cells
    return covered(*foot).any(axis=1).reshape(shape), covered(*point)[:, 0].reshape(shape) & inside


def _point_inside(traj: torch.Tensor, card: PlanningProtocol) -> np.ndarray:
    """(m, T) bool: the centre-point cell is on the grid (off-grid points are skipped)."""
    pr, pc = point_indices(traj, card)
    size = card.grid_size
    return (pr >= 0) & (pr < size) & (pc >= 0) & (pc < size)


def window_flags(pred: torch.Tensor, gt: torch.Tensor, boxes: np.ndarray, si: np.ndarray, ti: np.ndarray,
                 card: PlanningProtocol, gt_mask: np.ndarray, lidar2ego: Optional[np.ndarray] = None,
                 boundary: Optional[Tuple[np.ndarray, np.ndarray, np.ndarray]] = None,
                 chunk: int = CHUNK_SAMPLES) -> Dict[str, np.ndarray]:
    """The flags of :func:`flags_from_grids` without whole grids: only the raster cells under each footprint and
    centre point are computed (:func:`ddeval.metrics.raster.cells_covered`), ``chunk`` samples at a time.

    Args:
        pred, gt: (m, T, 2) trajectories in the protocol frame.
        boxes, si, ti: (B, 7) obstacle boxes (lidar frame) with their sample (sorted) and step indices.
        gt_mask: (m, T) GT mask (``masked_step_occupancy``); lidar2ego: (m, 4, 4) or None (ego-frame cards).
        boundary: road-boundary cell segments (p0 (E, 2), p1 (E, 2), owner sample (E,), sorted) or None.
    """
    m, t, _ = pred.shape
    size = card.grid_size
    ignore = np.zeros((m, t), dtype=bool)
    _ignore_masked(card, ignore, gt_mask)
    use = lidar2ego is not None and card.ego_frame
    parts: Dict[str, list] = {}
    for lo in range(0, m, chunk):
        hi = min(m, lo + chunk)
        b0, b1 = np.searchsorted(si, [lo, hi])
        g_cells = [_cells(footprint_indices(gt[lo:hi], card)), _cells(_clipped_points(gt[lo:hi], card))]
        c_cells = [_cells(footprint_indices(pred[lo:hi], card)), _cells(_clipped_points(pred[lo:hi], card))]
        g_in, c_in = _point_inside(gt[lo:hi], card), _point_inside(pred[lo:hi], card)
        near = b0 + np.nonzero(_near_windows(boxes[b0:b1], (si[b0:b1] - lo) * t + ti[b0:b1], g_cells + c_cells,
                                             card, lidar2ego[si[b0:b1]] if use else None))[0]
        verts = box_vertices(boxes[near], card, lidar2ego[si[near]] if use else None)
        key = (si[near] - lo) * t + ti[near]
        slot = np.arange((hi - lo) * t)
        shape = (hi - lo, t)

        def on_boxes(rows: np.ndarray, cols: np.ndarray, windows: tuple) -> np.ndarray:
            return cells_covered((size, size), verts, key, slot, rows, cols, windows=windows)

        ign = ignore[lo:hi]
        g, _ = _tests(g_cells, g_in, shape, on_boxes)
        c, point = _tests(c_cells, c_in, shape, on_boxes)
        g, c = g | ign, c | ign
        point |= ign & c_in
        out = {"col": c, "gt_col": g, "obj_col": point & ~g, "obj_box_col": c & ~g}
        if boundary is not None:
            p0, p1, owner = boundary
            e0, e1 = np.searchsorted(owner, [lo, hi])
            segs = np.stack([p0[e0:e1], p1[e0:e1]], axis=1)
            sample = slot // t

            def on_lines(rows: np.ndarray, cols: np.ndarray, windows: tuple) -> np.ndarray:
                return cells_covered((size, size), segs, owner[e0:e1] - lo, sample, rows, cols, fill=False,
                                     windows=windows)

            gb, _ = _tests(g_cells, g_in, shape, on_lines)
            cb, pb = _tests(c_cells, c_in, shape, on_lines)
            out["obj_box_col_plus"] = cb & ~gb
            out["obj_col_plus"] = pb & ~gb
        for k, v in out.items():
            parts.setdefault(k, []).append(v)
    if m == 0:
        empty = np.zeros((0, t), dtype=bool)
        keys = ["col", "gt_col", "obj_col", "obj_box_col"] + (["obj_box_col_plus", "obj_col_plus"]
                                                               if boundary is not None else [])
        return {k: empty for k in keys}
    return {k: np.concatenate(v) for k, v in parts.items()}
