"""Open-loop planning metrics (L2, collision, road-boundary intersection) under every published nuScenes protocol.

``evaluate_planning`` reproduces, on the same inputs, the numbers of the reference implementation named by the
protocol card (``ddeval.metrics.protocols``): its sample selection, per-step accumulators (including their float32
arithmetic), collision test and aggregation. It never modifies its inputs and has no Python loop over boxes.

Frames: trajectories and boxes are in the current LIDAR_TOP frame (x right, y forward, metres); waypoints are
absolute, T = 6 steps of 0.5 s. ``bevplanner`` maps them into BEV-Planner's ego (rear-axle) frame, with each sample's
LIDAR_TOP calibration when ``lidar2ego=`` is given (``ddeval score`` passes the GT cache's), else the nominal one.
See ``docs/conventions.md`` for every protocol's quirks.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import pandas as pd
import shapely
import torch

from ddeval.errors import InputError
from ddeval.metrics.protocols import (CONVENTIONS, PROTOCOLS, PlanningProtocol, get_protocol,
                                      select_obstacles)
from ddeval.metrics.raster import draw_lines, fill_quads
from ddeval.vocab import COMMANDS

__all__ = ["evaluate_planning", "PROTOCOLS", "PlanningResult", "select_obstacles", "sparsedrive_yaw",
           "box_corners_bev"]

_F32 = np.float32


# ----------------------------------------------------------------------------------------------- inputs
def _as_tensor(x: Any, name: str) -> torch.Tensor:
    """Copy of ``x`` as a CPU tensor, keeping float32 / float64 (other dtypes become float64)."""
    t = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x).detach().cpu().clone()
    if t.dtype not in (torch.float32, torch.float64):
        t = t.to(torch.float64)
    return t


def _check(cond: bool, what: str, expected: str, received: Any) -> None:
    if not cond:
        raise ValueError(f"evaluate_planning: {what}: expected {expected}, received {received}")


def _flatten_boxes(future_boxes: Sequence[Sequence[Any]], n: int, t: int) -> Tuple[np.ndarray, np.ndarray,
                                                                                     np.ndarray]:
    """Stack N lists of T (M, 7) arrays into (B, 7) boxes with their sample and step indices."""
    _check(len(future_boxes) == n, "future_boxes", f"a list of N={n} lists", f"length {len(future_boxes)}")
    arrays, counts = [], []
    for i, per_sample in enumerate(future_boxes):
        _check(len(per_sample) == t, f"future_boxes[{i}]", f"T={t} arrays of shape (M, 7)",
               f"{len(per_sample)} arrays")
        for s, b in enumerate(per_sample):
            b = b.detach().cpu().numpy() if isinstance(b, torch.Tensor) else np.asarray(b)
            b = b.reshape(-1, b.shape[-1]) if b.size else np.zeros((0, 7))
            _check(b.shape[1] == 7, f"future_boxes[{i}][{s}]", "(M, 7) [x, y, z, l, w, h, yaw]", b.shape)
            arrays.append(b)
            counts.append(len(b))
    if not arrays:
        return np.zeros((0, 7)), np.zeros(0, int), np.zeros(0, int)
    dtype = np.result_type(*[a.dtype for a in arrays]) if arrays else np.float64
    dtype = dtype if dtype in (np.float32, np.float64) else np.float64
    slot = np.repeat(np.arange(n * t), counts)  # sample-major, as the loops above visit them
    return np.concatenate(arrays).astype(dtype, copy=False), slot // t, slot % t


# ------------------------------------------------------------------------------------- shared geometry
def _atan2_scalar_path(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``torch.atan2`` through torch's element-wise (non-SIMD) kernel.

    The references call atan2 on tensors of 1-5 elements, which torch evaluates with the scalar libm routine; its
    SIMD kernel (used for long contiguous tensors) differs in the last float32 bit for ~15 % of inputs. A strided
    view forces the scalar kernel, so the yaw of every waypoint is bit-identical to the reference's.
    """
    shape = y.shape
    yy = torch.stack([y.reshape(-1), y.reshape(-1)], dim=1)[:, 0]
    xx = torch.stack([x.reshape(-1), x.reshape(-1)], dim=1)[:, 0]
    return torch.atan2(yy, xx).reshape(shape)


def sparsedrive_yaw(traj: torch.Tensor) -> torch.Tensor:
    """SparseDrive's ``get_yaw`` for a batch: (N, T, 2) -> (N, T) yaw (radians, from +x), in the traj dtype.

    * ||q_T - q_1|| < 0.5 m (first to last *future* waypoint): every step gets pi/2 (straight ahead, +y);
    * otherwise central differences with q_0 = origin: psi_t = atan2(q_{t+1} - q_{t-1}), psi_T = atan2(q_T - q_{T-1});
      repeated waypoints give atan2(0, 0) = 0 (sideways), reversing points backwards.
    """
    n, t, _ = traj.shape
    cat = torch.cat([traj.new_zeros((n, 1, 2)), traj], dim=1)
    yaw = traj.new_zeros((n, t))
    if t > 1:
        d = cat[:, 2:] - cat[:, :-2]
        yaw[:, :-1] = _atan2_scalar_path(d[..., 1], d[..., 0])
    last = cat[:, -1] - cat[:, -2]
    yaw[:, -1] = _atan2_scalar_path(last[:, 1], last[:, 0])
    still = torch.linalg.norm(traj[:, -1] - traj[:, 0], dim=-1) < 0.5
    yaw[still] = traj.new_ones(()) * np.pi / 2
    return yaw


def box_corners_bev(boxes: np.ndarray) -> np.ndarray:
    """BEV corners of [x, y, z, l, w, h, yaw] boxes, l along yaw, as SparseDrive's ``box3d_to_corners`` computes them.

    Args:
        boxes: (B, 7), float32 or float64 (the arithmetic follows the reference: cos/sin in the box dtype, the
            rotation in float64).

    Returns:
        (B, 4, 2) float64 corners in the order (-l/2, -w/2), (-l/2, +w/2), (+l/2, +w/2), (+l/2, -w/2).
    """
    if boxes.dtype == np.float32:
        return _corners_elementwise(boxes)
    unit = np.array([[-0.5, -0.5, -0.5], [-0.5, 0.5, -0.5], [0.5, 0.5, -0.5], [0.5, -0.5, -0.5]])
    local = boxes[:, None, 3:6] * unit[None]  # (B, 4, 3) float64
    rot = np.tile(np.eye(3)[None], (len(boxes), 1, 1))
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1] = c, -s, s, c
    out = (rot[:, None] @ local[..., None])[..., 0] + boxes[:, None, :3]
    return out[..., :2]


def _corners_elementwise(boxes: np.ndarray) -> np.ndarray:
    """The same corners without the batched matmul, for float32 boxes.

    Products of float32 values are exact in float64, so the sums do not depend on the order in which a matmul
    would add them: the result is bit-identical to the matrix route (tests check it), and about 4x faster.
    """
    half = np.array([[-0.5, -0.5], [-0.5, 0.5], [0.5, 0.5], [0.5, -0.5]])
    lx = boxes[:, None, 3].astype(np.float64) * half[None, :, 0]
    ly = boxes[:, None, 4].astype(np.float64) * half[None, :, 1]
    c = np.cos(boxes[:, 6]).astype(np.float64)[:, None]
    s = np.sin(boxes[:, 6]).astype(np.float64)[:, None]
    return np.stack([(c * lx + (-s) * ly) + boxes[:, None, 0], (s * lx + c * ly) + boxes[:, None, 1]], axis=-1)


def _segments_any(flags: np.ndarray, owner: np.ndarray, size: int) -> np.ndarray:
    """OR-reduce per-pair flags into ``size`` buckets."""
    out = np.zeros(size, dtype=bool)
    out[owner[flags]] = True
    return out


# ------------------------------------------------------------------------------------ box-polygon test
def _ego_boxes_sparsedrive(traj: torch.Tensor, card: PlanningProtocol) -> np.ndarray:
    """(N, T, 2) -> (N*T, 7) ego boxes with the +0.5 m offset along the trajectory yaw (traj dtype)."""
    n, t, _ = traj.shape
    yaw = sparsedrive_yaw(traj)
    ego = traj.new_zeros((n, t, 7))
    ego[..., :2] = traj
    ego[..., 3:6] = ego.new_tensor([card.ego_length, card.ego_width, 1.56])
    ego[..., 6] = yaw
    ego[..., 0] += card.forward_offset * torch.cos(ego[..., 6])
    ego[..., 1] += card.forward_offset * torch.sin(ego[..., 6])
    return ego.reshape(n * t, 7).numpy()


def _box_collisions(traj: torch.Tensor, boxes: np.ndarray, owner: np.ndarray, card: PlanningProtocol
                    ) -> np.ndarray:
    """SparseDrive collision: ego polygon ``intersects`` any obstacle polygon (touching counts). -> (N, T) bool."""
    n, t, _ = traj.shape
    ego = _ego_boxes_sparsedrive(traj, card)
    if len(boxes) == 0:
        return np.zeros((n, t), dtype=bool)
    # Conservative pre-filter: centres farther apart than the two half-diagonals (+1 cm) cannot intersect.
    e_ctr, b_ctr = ego[owner, :2].astype(np.float64), boxes[:, :2].astype(np.float64)
    e_rad = 0.5 * np.hypot(ego[owner, 3], ego[owner, 4])
    b_rad = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4]).astype(np.float64)
    gap = e_ctr - b_ctr
    near = gap[:, 0] ** 2 + gap[:, 1] ** 2 <= (e_rad + b_rad + 0.01) ** 2
    idx = np.nonzero(near)[0]
    hit = np.zeros(len(boxes), dtype=bool)
    if len(idx):  # exact polygon test, corners only for the candidate pairs
        ego_c = box_corners_bev(ego[owner[idx]])  # (P, 4, 2)
        box_c = box_corners_bev(boxes[idx])
        hit[idx] = shapely.intersects(shapely.polygons(ego_c), shapely.polygons(box_c))
    return _segments_any(hit, owner, n * t).reshape(n, t)


# ------------------------------------------------------------------------- lidar -> ego (BEV-Planner frames)
BOUNDARY_FRAMES = ("lidar", "ego")


def check_lidar2ego(lidar2ego: Any, n: int) -> Optional[np.ndarray]:
    """Validate per-sample LIDAR_TOP -> ego transforms: None, or (N, 4, 4) rigid matrices -> float64 copy.

    Raises:
        InputError: wrong shape, non-finite values, or not a rigid transform (R R^T = I, det R = 1, last row
            [0, 0, 0, 1], to 1e-6).
    """
    if lidar2ego is None:
        return None
    what = "evaluate_planning: lidar2ego"
    m = np.array(lidar2ego.detach().cpu() if isinstance(lidar2ego, torch.Tensor) else lidar2ego, dtype=np.float64)
    if m.shape != (n, 4, 4):
        raise InputError(what, f"({n}, 4, 4) LIDAR_TOP -> ego transforms, one per sample (or None)",
                         f"shape {m.shape}")
    if not np.isfinite(m).all():
        raise InputError(what, "finite values", "NaN or inf")
    rot = m[:, :3, :3]
    ortho = float(np.abs(rot @ np.swapaxes(rot, 1, 2) - np.eye(3)).max()) if n else 0.0
    bottom = float(np.abs(m[:, 3] - [0.0, 0.0, 0.0, 1.0]).max()) if n else 0.0
    if ortho > 1e-6 or bottom > 1e-6 or (n and np.linalg.det(rot).min() < 0):
        raise InputError(what, "rigid transforms (orthonormal R with det 1, last row [0, 0, 0, 1])",
                         f"max |R R^T - I| = {ortho:.3g}, max |last row - [0, 0, 0, 1]| = {bottom:.3g}")
    return m


def waypoint_axes(lidar2ego: np.ndarray) -> np.ndarray:
    """(N, 2, 2) map A with d_ego = A (x, y) for horizontal displacements given in the lidar frame.

    A LIDAR_TOP displacement (x, y) in the (tilted) lidar frame is the xy part of R^T d for the ego-frame
    displacement d; nuScenes ego poses are planar, so d_z = 0 and d_xy = (R[:2, :2]^T)^-1 (x, y) exactly.
    (R[:2, :2] itself differs by second order in the LIDAR_TOP tilt of ~1.4 degrees: up to ~2 cm over 30 m.)
    """
    return np.linalg.inv(np.swapaxes(lidar2ego[:, :2, :2], 1, 2))


def _lidar_to_grid_xy(xy: torch.Tensor, card: PlanningProtocol, lidar2ego: Optional[np.ndarray] = None
                      ) -> torch.Tensor:
    """Apply the card's lidar -> protocol-frame map to (N, T, 2) trajectories (BEV-Planner: ego axes, x forward,
    y left), keeping their dtype.

    No translation: BEV-Planner's trajectories are LIDAR_TOP displacements from the current lidar position, so they
    keep the lidar origin. ``lidar2ego`` (N, 4, 4): each sample's calibration (:func:`waypoint_axes`); None: the
    nominal one, an exact -90 degree rotation (x_e, y_e) = (y, -x).
    """
    if not card.ego_frame:
        return xy
    if lidar2ego is None:
        return torch.stack([xy[..., 1], -xy[..., 0]], dim=-1)
    axes = torch.from_numpy(waypoint_axes(lidar2ego))
    return torch.einsum("nij,ntj->nti", axes, xy.to(torch.float64)).to(xy.dtype)


def _boxes_to_ego(boxes: np.ndarray, lidar2ego: np.ndarray) -> np.ndarray:
    """Lidar-frame boxes (B, 7) [x, y, z, l, w, h, yaw] -> ego frame with each box's own transform (B, 4, 4).

    Centres: p_e = R p + t (3-D). Yaw: the heading (cos, sin), a horizontal direction, mapped by
    :func:`waypoint_axes` (exact for upright boxes: nuScenes annotations and ego poses are yaw-only), then atan2.
    """
    out = np.array(boxes, dtype=np.float64)
    out[:, :3] = np.einsum("bij,bj->bi", lidar2ego[:, :3, :3], out[:, :3]) + lidar2ego[:, :3, 3]
    heading = np.einsum("bij,bj->bi", waypoint_axes(lidar2ego), np.stack([np.cos(out[:, 6]), np.sin(out[:, 6])], -1))
    out[:, 6] = np.arctan2(heading[:, 1], heading[:, 0])
    return out


def _nominal_lidar_to_ego(points: np.ndarray, card: PlanningProtocol) -> np.ndarray:
    """(..., 2) lidar-frame positions (box corners, boundary points) -> BEV-Planner's ego frame under the nominal
    calibration: (x_e, y_e) = (y + obstacle_forward_shift, -x)."""
    return np.stack([points[..., 1] + card.obstacle_forward_shift, -points[..., 0]], axis=-1)


def _points_to_ego(points: np.ndarray, lidar2ego: np.ndarray) -> np.ndarray:
    """2-D lidar-frame map points (P, 2) -> ego frame with one (4, 4) transform: p_e = Rot(heading) p + t_xy.

    ddeval's map polylines (``map_annos``) are the global map turned by the lidar's heading (tilt ignored), so the
    exact ego-frame counterpart is the rotation by the calibration's heading atan2(R[1, 0], R[0, 0]) plus t_xy.
    """
    yaw = np.arctan2(lidar2ego[1, 0], lidar2ego[0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * points[:, 0] - s * points[:, 1] + lidar2ego[0, 3],
                     s * points[:, 0] + c * points[:, 1] + lidar2ego[1, 3]], axis=-1)


# --------------------------------------------------------------------------------------- grid protocols
def _footprint_cells(card: PlanningProtocol) -> np.ndarray:
    """Integer (fwd, lat) pixel coordinates strictly inside the axis-aligned footprint (skimage.draw.polygon)."""
    bx = float(np.float32(-card.grid_bound + card.grid_res / 2))
    dx = float(np.float32(card.grid_res))
    fwd = np.array([-card.ego_length / 2 + card.forward_offset, card.ego_length / 2 + card.forward_offset])
    lat = np.array([-card.ego_width / 2, card.ego_width / 2])
    f_px, l_px = (fwd - bx) / dx, (lat - bx) / dx
    for lo_hi in (f_px, l_px):
        assert not np.any(lo_hi == np.round(lo_hi)), "footprint edge on an integer pixel: skimage rule ambiguous"
    rows = np.arange(int(np.ceil(f_px[0])), int(np.floor(f_px[1])) + 1)
    cols = np.arange(int(np.ceil(l_px[0])), int(np.floor(l_px[1])) + 1)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    return np.stack([rr.ravel(), cc.ravel()], axis=-1)  # (K, 2)


def _bev_rotated_cells(traj: torch.Tensor, card: PlanningProtocol) -> np.ndarray:
    """BEV-Planner footprint cell offsets per step, rotated by the segment heading (0 below 1 m). -> (N, T, K, 2)."""
    rc = _footprint_cells(card)
    ratio = np.float32(-card.grid_bound + card.grid_res / 2) / np.float32(card.grid_res)  # float32, as bx/dx
    rc_ori = rc + ratio
    n, t, _ = traj.shape
    cat = torch.cat([traj.new_zeros((n, 1, 2)), traj], dim=1)
    delta = cat[:, 1:] - cat[:, :-1]
    ang = _atan2_scalar_path(delta[..., 1], delta[..., 0])
    slow = torch.linalg.norm(delta, dim=-1) < 1
    ang = torch.where(slow, torch.zeros_like(ang), ang)
    s, c = torch.sin(-ang).to(torch.float32), torch.cos(-ang).to(torch.float32)
    rot = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2).numpy()  # (N, T, 2, 2)
    out = rc_ori[None, None] @ rot - ratio  # (N, T, K, 2)
    return np.round(out).astype(np.int64)


def _footprint_indices(xy: torch.Tensor, card: PlanningProtocol) -> Tuple[np.ndarray, np.ndarray]:
    """(row, col) grid indices of every footprint cell at every step, clipped to the grid. -> 2 x (N, T, K).

    ``xy`` (N, T, 2): trajectories already in the protocol frame (:func:`_lidar_to_grid_xy`).
    """
    size = card.grid_size
    dx = torch.tensor(card.grid_res, dtype=torch.float32)
    if card.name == "bevplanner":
        cells = _bev_rotated_cells(xy, card)
        px = (xy / dx).numpy()[:, :, None, :] + cells  # (N, T, K, 2): (x index, y index)
        r = np.clip(px[..., 0].astype(np.int32), 0, size - 1)
        c = np.clip(px[..., 1].astype(np.int32), 0, size - 1)
        return c, r  # grid row = y index, col = x index
    rc = _footprint_cells(card)[None, None]
    if card.grid_axes == "row=+y,col=-x":  # ST-P3 / AD-MLP: one x-flip, (fwd, left)
        fwd_lat = torch.stack([xy[..., 1], -xy[..., 0]], dim=-1)
    else:  # VAD, UniAD: no net flip, (y, x)
        fwd_lat = torch.stack([xy[..., 1], xy[..., 0]], dim=-1)
    px = (fwd_lat / dx).numpy()[:, :, None, :] + rc
    if card.footprint_rows == "vad":
        r = (size - px[..., 0]).astype(np.int32)
    else:
        r = px[..., 0].astype(np.int32)
    c = px[..., 1].astype(np.int32)
    return np.clip(r, 0, size - 1), np.clip(c, 0, size - 1)


def _point_indices(xy: torch.Tensor, card: PlanningProtocol) -> Tuple[np.ndarray, np.ndarray]:
    """(row, col) of the centre-point check (``obj_col``), unclipped, in the traj dtype arithmetic. -> 2 x (N, T).

    ``xy`` (N, T, 2): trajectories already in the protocol frame (:func:`_lidar_to_grid_xy`).
    """
    bx = torch.tensor(-card.grid_bound + card.grid_res / 2, dtype=torch.float32)
    dx = torch.tensor(card.grid_res, dtype=torch.float32)
    x, y = xy[..., 0], xy[..., 1]
    if card.point_lookup == "stp3":
        col_src = -x if card.grid_axes == "row=+y,col=-x" else x
        return ((y - bx) / dx).long().numpy(), ((col_src - bx) / dx).long().numpy()
    if card.point_lookup == "vad_bug":
        return ((-bx / 2 - y) / dx).long().numpy(), ((-bx / 2 + x) / dx).long().numpy()
    if card.point_lookup == "bevplanner":
        return ((-bx + y) / dx).long().numpy(), ((-bx + x) / dx).long().numpy()
    raise ValueError(f"unknown point lookup {card.point_lookup!r}")


def _box_vertices(boxes: np.ndarray, card: PlanningProtocol, lidar2ego: Optional[np.ndarray] = None) -> np.ndarray:
    """Integer OpenCV vertices (x = col, y = row) of the obstacle boxes under the card's label code. -> (B, 4, 2).

    ``lidar2ego`` (B, 4, 4): each box's LIDAR_TOP -> ego transform (BEV-Planner only; None = nominal calibration).
    """
    bx = -card.grid_bound + card.grid_res / 2
    res = card.grid_res
    if card.label_rounding == "trunc":  # BEV-Planner: int((v - bx) / dx) with float32 constants, ego axes
        if lidar2ego is not None:  # per-sample calibration
            ego = box_corners_bev(_boxes_to_ego(boxes, lidar2ego))
        else:
            ego = _nominal_lidar_to_ego(box_corners_bev(boxes.astype(np.float64)), card)
        bx32, dx32 = float(np.float32(bx)), float(np.float32(res))
        return np.trunc((ego - bx32) / dx32).astype(np.int64)  # (x_e, y_e) = (col, row)
    corners = box_corners_bev(boxes.astype(np.float64))  # lidar frame
    x, y = corners[..., 0], corners[..., 1] + card.obstacle_forward_shift  # shift: lidar -> grid origin (forward)
    if card.grid_axes == "row=+y,col=-x":  # ST-P3: row forward, col left
        row = np.round((y - bx + res / 2) / res)
        col = np.round((-x - bx + res / 2) / res)
    elif card.grid_axes == "row=-y,col=+x":  # VAD cv frame
        col = np.round((x - bx + res / 2) / res)
        row = np.round((-y - bx + res / 2) / res)
    else:  # UniAD: row = y, col = x
        row = np.round((y - bx + res / 2) / res)
        col = np.round((x - bx + res / 2) / res)
    return np.stack([col, row], axis=-1).astype(np.int64)


def rasterise_obstacles(future_boxes: Sequence[Sequence[Any]], protocol: "str | PlanningProtocol",
                        gt_mask: Optional[np.ndarray] = None, lidar2ego: Optional[Any] = None) -> np.ndarray:
    """Occupancy grids of obstacle boxes in the protocol's own layout and label code. -> (N, T, H, W) bool.

    Every box is drawn as the reference draws it (one ``cv2.fillPoly`` per box; emulated, vectorised). Under
    ``uniad`` a step whose GT mask is 0 becomes a fully occupied "ignore" frame (UniAD fills it with 255).
    ``lidar2ego`` (N, 4, 4): per-sample LIDAR_TOP -> ego transforms for ``bevplanner`` (None = the nominal
    calibration); other protocols ignore it.
    """
    card = get_protocol(protocol)
    n = len(future_boxes)
    t = card.horizon
    boxes, si, ti = _flatten_boxes(future_boxes, n, t)
    size = card.grid_size
    l2e = check_lidar2ego(lidar2ego, n)
    use = l2e is not None and card.ego_frame
    verts = _box_vertices(boxes, card, l2e[si] if use else None)
    occ = np.zeros((n, t, size, size), dtype=bool)
    chunk = max(1, (4_000_000 // (size * size)) // t)  # samples per chunk: bounded scratch memory
    for lo in range(0, n, chunk):  # memory chunking only; each chunk is one vectorised call
        sel = (si >= lo) & (si < lo + chunk)
        m = min(chunk, n - lo)
        occ[lo:lo + m] = fill_quads((m * t, size, size), (si[sel] - lo) * t + ti[sel], verts[sel]).reshape(
            m, t, size, size)
    if card.masked_step_occupancy == "ignore_frame" and gt_mask is not None:
        occ[np.asarray(gt_mask) == 0] = True
    return occ


def rasterise_boundaries(boundaries: Sequence[Sequence[Any]], protocol: "str | PlanningProtocol" = "bevplanner",
                         lidar2ego: Optional[Any] = None, boundaries_frame: str = "lidar") -> np.ndarray:
    """BEV-Planner's road-boundary raster: polylines -> cells (clip, truncate), ``cv2.line`` width 1. -> (N, H, W).

    Args:
        boundaries: N lists of (P, 2) polylines, metres.
        protocol: the card (``bevplanner``).
        lidar2ego: (N, 4, 4) per-sample LIDAR_TOP -> ego transforms for lidar-frame polylines (None = nominal:
            (x_e, y_e) = (y + 0.985793, -x)); per sample p_e = Rot(heading) p + t_xy (:func:`_points_to_ego`).
        boundaries_frame: "lidar" (2-D lidar frame, as ``map_annos``) or "ego": BEV-Planner's own ego-frame
            points (GT cache ``bevplanner_boundary_*``), rasterised as the reference does, in float32:
            int(clip((float32(p) - bx) / dx, 0, 999)).
    """
    card = get_protocol(protocol)
    if boundaries_frame not in BOUNDARY_FRAMES:
        raise InputError("boundaries_frame", f"one of {list(BOUNDARY_FRAMES)}", repr(boundaries_frame))
    l2e = check_lidar2ego(lidar2ego, len(boundaries)) if boundaries_frame == "lidar" else None
    size = card.grid_size
    bx32, dx32 = float(np.float32(-card.grid_bound + card.grid_res / 2)), float(np.float32(card.grid_res))
    p0s, p1s, owner = [], [], []
    for i, lines in enumerate(boundaries):
        for line in lines:
            if boundaries_frame == "ego":
                pts = np.asarray(line, dtype=np.float32).reshape(-1, 2)
                cells = np.clip((pts - np.float32(bx32)) / np.float32(dx32), 0, size - 1).astype(np.int64)
            else:
                pts = np.asarray(line, dtype=np.float64).reshape(-1, 2)
                ego = _nominal_lidar_to_ego(pts, card) if l2e is None else _points_to_ego(pts, l2e[i])
                cells = np.clip((ego - bx32) / dx32, 0, size - 1).astype(np.int64)
            p0s.append(cells[:-1])
            p1s.append(cells[1:])
            owner.append(np.full(len(cells) - 1, i))
    if not p0s:
        return np.zeros((len(boundaries), size, size), dtype=bool)
    return draw_lines((len(boundaries), size, size), np.concatenate(owner), np.concatenate(p0s),
                      np.concatenate(p1s))


def _grid_lookup(occ: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """occ (N, T, H, W) at (N, T, ...) indices -> (N, T, ...) bool."""
    n, t = occ.shape[:2]
    ni = np.arange(n).reshape((n,) + (1,) * (rows.ndim - 1))
    tj = np.arange(t).reshape((1, t) + (1,) * (rows.ndim - 2))
    return occ[ni, tj, rows, cols]


def _grid_collisions(traj: torch.Tensor, occ: np.ndarray, card: PlanningProtocol
                     ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Footprint collision (N, T), point value (N, T) and point in-grid flag (N, T)."""
    r, c = _footprint_indices(traj, card)
    foot = _grid_lookup(occ, r, c).any(axis=-1)
    pr, pc = _point_indices(traj, card)
    size = card.grid_size
    inside = (pr >= 0) & (pr < size) & (pc >= 0) & (pc < size)
    point = _grid_lookup(occ, np.clip(pr, 0, size - 1), np.clip(pc, 0, size - 1)) & inside
    return foot, point, inside


# ---------------------------------------------------------------------------------------- accumulators
def _seq_sum_f32(values: np.ndarray) -> np.ndarray:
    """The references' float32 accumulator ``acc += value`` over samples, in order. (N, T) -> (T,) float32."""
    if values.dtype == np.float32:
        return np.cumsum(values, axis=0, dtype=np.float32)[-1] if len(values) else np.zeros(values.shape[1], _F32)
    acc = np.zeros(values.shape[1], dtype=_F32)
    for row in values:  # float64 value added into a float32 tensor: computed in float64, stored in float32
        acc = (acc.astype(np.float64) + row).astype(_F32)
    return acc


def _rate_f32(total: np.ndarray, n: int) -> np.ndarray:
    """``accumulator / total`` as torch computes it (float32 / int64 -> float32), returned as float64."""
    return (torch.from_numpy(np.asarray(total, dtype=_F32)) / torch.tensor(n)).double().numpy()


def _f32_mean_prefix(per_step: np.ndarray, k: int) -> float:
    """``tensor_float32[:k].mean()`` (ST-P3 / UniAD 'stp3' strategy)."""
    return float(torch.tensor(per_step[:k], dtype=torch.float32).mean())


def _vad_ade(err: np.ndarray, k: int) -> np.ndarray:
    """VAD / BEV-Planner ``compute_L2``: sum of the first k step errors in the traj dtype, / k. -> (N,) float64."""
    acc = np.zeros(len(err), dtype=err.dtype)
    for j in range(k):
        acc = (acc + err[:, j]).astype(err.dtype)
    return (acc / err.dtype.type(k)).astype(np.float64)


def _seq_mean64(values: np.ndarray) -> float:
    """Python-float running sum over samples / count (``metric_dict[k] += ...; / num_valid``)."""
    return float(np.cumsum(values.astype(np.float64))[-1] / len(values)) if len(values) else float("nan")


# --------------------------------------------------------------------------------------------- results
@dataclass
class PlanningResult:
    """L2 / collision result of one protocol.

    Attributes:
        protocol: the protocol card the numbers were computed under.
        num_samples: samples the protocol evaluated (after its skip rule); ``num_skipped`` the others.
        per_step: ``{"L2", "obj_col", "obj_box_col", "gt_col"[, "obj_box_col_plus"]}`` -> (T,) float64; rates are
            fractions (not %). Per-step values are the protocol's own accumulators (float32 where the reference is).
        per_sample: one row per input sample: ``index``, ``token``, ``evaluated``, ``skip_reason``, ``command``,
            ``L2_t``, ``col_t`` (predicted footprint/box hit), ``gt_col_t``, ``obj_box_col_t``, ``obj_col_t``.
        breakdown: native tables per command (right / left / straight) and per motion (moving / stationary).
    """

    protocol: PlanningProtocol
    num_samples: int
    num_skipped: int
    per_step: Dict[str, np.ndarray]
    per_sample: pd.DataFrame
    native: Dict[str, List[float]]
    flags: Dict[str, np.ndarray] = field(repr=False, default_factory=dict)
    breakdown: Dict[str, Dict[str, Any]] = field(default_factory=dict)

    def table(self, convention: Optional[str] = None) -> Dict[str, List[float]]:
        """``{"L2": [1s, 2s, 3s, avg], "obj_col": [...], "obj_box_col": [...], ...}``; avg = mean of 1/2/3 s.

        Args:
            convention: "avg_up_to_t", "at_t", "any_up_to_t" (fraction of samples with a hit at any step <= t;
                L2 stays avg-up-to-t) or None for the protocol's published convention (reference-exact numbers).
        """
        if convention is None:
            return {k: list(v) for k, v in self.native.items()}
        if convention not in CONVENTIONS:
            raise ValueError(f"unknown convention {convention!r}; expected one of {CONVENTIONS} or None")
        out: Dict[str, List[float]] = {}
        for key, vals in self.per_step.items():
            cols = []
            for step in self.protocol.report_steps:
                if convention == "at_t":
                    cols.append(float(vals[step - 1]))
                elif convention == "any_up_to_t" and key != "L2" and key in self.flags:
                    f = self.flags[key]
                    cols.append(float(f[:, :step].any(1).mean()) if len(f) else float("nan"))
                elif self.protocol.name in ("uniad", "stp3"):  # float32 ``value[:k].mean()``
                    cols.append(_f32_mean_prefix(vals, step))
                else:
                    cols.append(float(np.mean(vals[:step])))
            out[key] = cols + [float(np.mean(cols))]
        return out

    def to_dict(self) -> Dict[str, Any]:
        """JSON-serialisable summary including the protocol card."""
        return {
            "protocol": self.protocol.to_dict(),
            "num_samples": self.num_samples,
            "num_skipped": self.num_skipped,
            "per_step": {k: [float(x) for x in v] for k, v in self.per_step.items()},
            "table": self.table(),
            "tables": {c: self.table(c) for c in CONVENTIONS},
            "breakdown": self.breakdown,
            "units": {"L2": "m", "rates": "fraction"},
        }


# ---------------------------------------------------------------------------------------- the protocols
def _native_tables(card: PlanningProtocol, err: np.ndarray, flags: Dict[str, np.ndarray],
                   per_step: Dict[str, np.ndarray]) -> Dict[str, List[float]]:
    """The published table, computed along the reference's own route (per-sample means, float32 prefixes...)."""
    steps = card.report_steps
    out: Dict[str, List[float]] = {}
    if card.name in ("vad", "bevplanner"):
        out["L2"] = [_seq_mean64(_vad_ade(err, k)) for k in steps]
        for key, f in flags.items():
            if card.name == "vad" or (key == "obj_col_plus"):
                vals = [torch.from_numpy(f[:, :k].astype(_F32)).mean(1).double().numpy() for k in steps]
            else:  # BEV-Planner: max over the first k steps
                vals = [f[:, :k].any(1).astype(np.float64) for k in steps]
            out[key] = [_seq_mean64(v) for v in vals]
    else:
        for key, vals in per_step.items():
            if card.name == "sparsedrive":
                out[key] = [float(np.array(vals[:k]).mean()) for k in steps]
            elif card.name == "stp3":
                out[key] = [_f32_mean_prefix(vals, k) for k in steps]
            else:  # uniad: value at t
                out[key] = [float(vals[k - 1]) for k in steps]
    return {k: v + [float(sum(v) / len(v))] for k, v in out.items()}


def _l2_errors(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor, card: PlanningProtocol) -> np.ndarray:
    """Per-step L2 (N, T) in the reference's arithmetic (masked sqrt for SparseDrive / UniAD)."""
    sq = (pred - gt) ** 2
    if card.name in ("sparsedrive", "uniad"):
        sq = sq * mask[..., None].to(sq.dtype if mask.dtype == torch.bool else mask.dtype)
    return torch.sqrt(sq.sum(dim=-1)).numpy()


def _collisions(card: PlanningProtocol, pred: torch.Tensor, gt: torch.Tensor, boxes_flat: Tuple,
                occ: Optional[np.ndarray], boundary: Optional[np.ndarray]) -> Dict[str, np.ndarray]:
    """Per-sample per-step flags: pred hit ``col``, ``gt_col``, ``obj_col``, ``obj_box_col`` (+ boundary).

    ``pred`` / ``gt`` (N, T, 2) are lidar-frame for ``box_polygon`` and in the protocol frame for the grids.
    """
    n, t, _ = pred.shape
    if card.collision_test == "box_polygon":
        boxes, si, ti = boxes_flat
        owner = si * t + ti
        g = _box_collisions(gt, boxes, owner, card)
        c = _box_collisions(pred, boxes, owner, card)
        return {"col": c, "gt_col": g, "obj_col": g, "obj_box_col": c & ~g}
    g, _, _ = _grid_collisions(gt, occ, card)
    c, point, _ = _grid_collisions(pred, occ, card)
    out = {"col": c, "gt_col": g, "obj_col": point & ~g, "obj_box_col": c & ~g}
    if boundary is not None:
        bnd = np.broadcast_to(boundary[:, None], (n, t) + boundary.shape[1:])
        gb, _, _ = _grid_collisions(gt, bnd, card)
        cb, pb, _ = _grid_collisions(pred, bnd, card)
        out["obj_box_col_plus"] = cb & ~gb
        out["obj_col_plus"] = pb & ~gb
    return out


def _aggregate(card: PlanningProtocol, err: np.ndarray, flags: Dict[str, np.ndarray]
               ) -> Tuple[Dict[str, np.ndarray], Dict[str, List[float]]]:
    """Per-step accumulators and the native table over the evaluated samples."""
    n = len(err)
    report = {k: flags[k] for k in ("obj_col", "obj_box_col", "gt_col", "obj_box_col_plus", "obj_col_plus")
              if k in flags}
    if n == 0:
        nan = np.full(card.horizon, np.nan)
        per_step = {"L2": nan, **{k: nan for k in report}}
        return per_step, {k: [float("nan")] * 4 for k in per_step}
    if card.name in ("vad", "bevplanner"):
        per_step = {"L2": err.astype(np.float64).mean(0), **{k: v.mean(0) for k, v in report.items()}}
    else:
        per_step = {"L2": _rate_f32(_seq_sum_f32(err), n),
                    **{k: _rate_f32(v.sum(0), n) for k, v in report.items()}}
    native = _native_tables(card, err, {k: v for k, v in report.items() if k != "gt_col"}, per_step)
    if "gt_col" in report:
        native["gt_col"] = _native_tables(card, err, {"gt_col": report["gt_col"]},
                                          {"gt_col": per_step["gt_col"]})["gt_col"]
    return per_step, native


def _commands_index(commands: Any, n: int) -> np.ndarray:
    """(N,) int in {0: right, 1: left, 2: straight} from an index vector or (N, 3) one-hot."""
    c = np.asarray(commands.detach().cpu() if isinstance(commands, torch.Tensor) else commands)
    if c.ndim == 2:
        _check(c.shape == (n, 3), "commands", f"(N,) or one-hot (N, 3) [right, left, straight], N={n}", c.shape)
        return c.argmax(1)
    _check(c.shape == (n,), "commands", f"(N,) ints 0=right 1=left 2=straight, N={n}", c.shape)
    return c.astype(int)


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
        future_boxes: N lists of T arrays (M, 7) [x, y, z, l, w, h, yaw] (lidar frame, l along yaw); every box is an
            obstacle (apply :func:`select_obstacles` first). Needed unless ``occupancy`` is given (grid protocols).
        protocol: a name from ``PROTOCOLS`` or a card.
        occupancy: optional (N, T, H, W) grids in the protocol's layout (nonzero = occupied), replacing
            rasterisation of ``future_boxes``.
        tokens: optional N sample tokens for ``per_sample``.
        commands: optional (N,) command index or (N, 3) one-hot [right, left, straight] for the per-command breakdown.
        boundaries: optional N lists of (P, 2) GT road-boundary polylines for BEV-Planner's road-boundary
            intersection (``obj_box_col_plus``), in the frame named by ``boundaries_frame``.
        stationary_threshold: a sample is "stationary" when its GT displacement at the last step is below this (m).
        lidar2ego: optional (N, 4, 4) float64 LIDAR_TOP -> ego transforms, one per sample (GT cache
            ``lidar2ego_*``), used by ``bevplanner`` only (the other protocols are lidar-frame and ignore it):
            waypoints (pred and GT) p_e = (R[:2, :2]^T)^-1 p (lidar displacements in ego axes), boxes R c + t with
            the heading mapped alike (the yaw column read as the box's BEV heading in the lidar frame, GT cache
            ``fut_box_heading``), lidar-frame boundaries Rot(heading) p + t_xy. None: the nominal calibration, an
            exact -90 degree rotation and the lidar 0.985793 m ahead of the rear axle (card 1.1 behaviour).
        boundaries_frame: "lidar" (2-D lidar frame, like ``map_annos``) or "ego" (BEV-Planner's own ego-frame
            boundary points, GT cache ``bevplanner_boundary_*``; drawn as given, float32 cell arithmetic).

    Returns:
        A :class:`PlanningResult`. N = 0 (or every sample skipped) gives ``num_samples = 0`` and NaN rates.

    Raises:
        ValueError: on a shape mismatch (the message gives the expected and received shapes) or unknown protocol.
        InputError: a bad ``lidar2ego`` (shape, non-finite, not rigid) or ``boundaries_frame``.
    """
    card = get_protocol(protocol)
    pred, gt = _as_tensor(pred_traj, "pred_traj"), _as_tensor(gt_traj, "gt_traj")
    _check(pred.ndim == 3 and pred.shape[1:] == (card.horizon, 2), "pred_traj", f"(N, {card.horizon}, 2)",
           tuple(pred.shape))
    n = pred.shape[0]
    _check(tuple(gt.shape) == tuple(pred.shape), "gt_traj", f"{tuple(pred.shape)} (same as pred_traj)",
           tuple(gt.shape))
    mask = torch.as_tensor(np.asarray(gt_mask) if not isinstance(gt_mask, torch.Tensor) else gt_mask).clone()
    _check(tuple(mask.shape) == (n, card.horizon), "gt_mask", f"({n}, {card.horizon})", tuple(mask.shape))
    if tokens is not None:
        _check(len(tokens) == n, "tokens", f"{n} tokens", len(tokens))
    cmd = _commands_index(commands, n) if commands is not None else None
    l2e = check_lidar2ego(lidar2ego, n)
    if boundaries_frame not in BOUNDARY_FRAMES:
        raise InputError("evaluate_planning: boundaries_frame", f"one of {list(BOUNDARY_FRAMES)}",
                         repr(boundaries_frame))

    keep = np.ones(n, dtype=bool) if card.sample_rule == "all" else (mask.numpy() != 0).all(1)
    idx = np.nonzero(keep)[0]
    l2e_sel = None if l2e is None else l2e[idx]
    occ = boxes_flat = bnd = None
    if card.collision_test == "box_polygon":
        _check(future_boxes is not None, "future_boxes", "N lists of T (M, 7) arrays for 'sparsedrive'", None)
        boxes, si, ti = _flatten_boxes(future_boxes, n, card.horizon)
        sel = keep[si]
        remap = np.cumsum(keep) - 1
        boxes_flat = (boxes[sel], remap[si[sel]], ti[sel])
    else:
        if occupancy is not None:
            o = occupancy.detach().cpu().numpy() if isinstance(occupancy, torch.Tensor) else np.asarray(occupancy)
            size = card.grid_size
            _check(o.shape == (n, card.horizon, size, size), "occupancy", f"({n}, {card.horizon}, {size}, {size})",
                   o.shape)
            occ = o[idx] != 0
        else:
            _check(future_boxes is not None, "future_boxes", "N lists of T (M, 7) arrays (or occupancy=)", None)
            _flatten_boxes(future_boxes, n, card.horizon)  # validates
            occ = rasterise_obstacles([future_boxes[i] for i in idx], card, mask.numpy()[idx], l2e_sel)
        if boundaries is not None:
            _check(len(boundaries) == n, "boundaries", f"{n} lists of (P, 2) polylines", len(boundaries))
            bnd = rasterise_boundaries([boundaries[i] for i in idx], card, l2e_sel, boundaries_frame)

    # the grid protocols' own frame (BEV-Planner: ego axes, where it also computes L2; the nominal map is a pure
    # rotation, a per-sample one stretches distances by at most ~3e-4 through the LIDAR_TOP tilt)
    p_sel, g_sel = pred[idx], gt[idx]
    if card.collision_test == "grid_footprint":
        p_sel, g_sel = _lidar_to_grid_xy(p_sel, card, l2e_sel), _lidar_to_grid_xy(g_sel, card, l2e_sel)
    err = _l2_errors(p_sel, g_sel, mask[idx], card)
    flags = _collisions(card, p_sel, g_sel, boxes_flat, occ, bnd)
    per_step, native = _aggregate(card, err, flags)
    report_flags = {k: v for k, v in flags.items() if k in per_step}
    result = PlanningResult(card, len(idx), n - len(idx), per_step,
                            _per_sample_frame(n, card, keep, err, flags, tokens, cmd), native, report_flags)
    result.breakdown = _breakdown(card, err, flags, gt[idx].numpy(), None if cmd is None else cmd[idx],
                                  stationary_threshold)
    return result


def _per_sample_frame(n: int, card: PlanningProtocol, keep: np.ndarray, err: np.ndarray,
                      flags: Dict[str, np.ndarray], tokens: Optional[Sequence[str]],
                      cmd: Optional[np.ndarray]) -> pd.DataFrame:
    """One row per input sample; skipped samples carry NaN metrics and their skip reason."""
    t = card.horizon
    data: Dict[str, Any] = {"index": np.arange(n), "token": list(tokens) if tokens is not None else [None] * n,
                            "evaluated": keep,
                            "skip_reason": np.where(keep, "", "incomplete_gt_mask").tolist()}
    if cmd is not None:
        data["command"] = [COMMANDS[c] for c in cmd]
    for j in range(t):
        col = np.full(n, np.nan)
        col[keep] = err[:, j]
        data[f"L2_{j + 1}"] = col
    for key in ("col", "gt_col", "obj_box_col", "obj_col", "obj_box_col_plus"):
        if key not in flags:
            continue
        for j in range(t):
            col = np.full(n, np.nan)
            col[keep] = flags[key][:, j]
            data[f"{key}_{j + 1}"] = col
    return pd.DataFrame(data)


def _breakdown(card: PlanningProtocol, err: np.ndarray, flags: Dict[str, np.ndarray], gt: np.ndarray,
               cmd: Optional[np.ndarray], stationary_threshold: float) -> Dict[str, Dict[str, Any]]:
    """Native tables per command and per motion class (moving / stationary by GT displacement at T)."""
    groups: Dict[str, np.ndarray] = {}
    if cmd is not None:
        for i, name in enumerate(COMMANDS):
            groups[f"command={name}"] = cmd == i
    disp = np.linalg.norm(gt[:, -1], axis=-1) if len(gt) else np.zeros(0)
    groups["motion=moving"] = disp >= stationary_threshold
    groups["motion=stationary"] = disp < stationary_threshold
    out = {}
    for name, sel in groups.items():
        _, native = _aggregate(card, err[sel], {k: v[sel] for k, v in flags.items()})
        out[name] = {"num_samples": int(sel.sum()), "table": native}
    return out
