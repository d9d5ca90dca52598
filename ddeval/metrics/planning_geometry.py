"""Ego and box geometry of the planning protocols: yaw rules, box corners, frames, footprint cells, box-polygon test.

Frames: inputs are in the current LIDAR_TOP frame (x right, y forward, metres). ``lidar_to_grid_xy`` maps them into
the protocol frame (identity, or BEV-Planner's ego axes: x forward, y left); the grid functions then read the card's
``grid_axes`` (row / column source axis and sign in that protocol frame).
"""
from __future__ import annotations

from typing import Any, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np
import shapely
import torch

from ddeval.errors import InputError
from ddeval.metrics.protocols import PlanningProtocol

BOUNDARY_FRAMES = ("lidar", "ego")


def card_error(card: PlanningProtocol, field: str, expected: str) -> InputError:
    """The InputError for a card field whose value this code does not implement."""
    return InputError(f"planning protocol card {card.name!r}: {field}", expected, repr(getattr(card, field)),
                      "use one of the documented values (ddeval.metrics.protocols.PlanningProtocol)")


# ----------------------------------------------------------------------------------------------- inputs
def check_input(cond: bool, what: str, expected: str, received: Any) -> None:
    """Raise the bad-input error of ``evaluate_planning`` unless ``cond``."""
    if not cond:
        raise InputError(f"evaluate_planning: {what}", expected, str(received))


class FlatBoxes(NamedTuple):
    """Obstacle boxes of N samples x T steps in one array (the form ``ddeval score`` builds from the GT cache).

    Attributes:
        boxes: (B, 7) [x, y, z, l, w, h, yaw], lidar frame, float32 or float64.
        sample: (B,) int sample index in [0, num_samples); step: (B,) int step index in [0, T).
        num_samples: N.
    """

    boxes: np.ndarray
    sample: np.ndarray
    step: np.ndarray
    num_samples: int

    def take(self, rows: np.ndarray) -> "FlatBoxes":
        """The boxes of samples ``rows`` (distinct indices), renumbered 0..len(rows)-1 in that order."""
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        new = np.full(self.num_samples, -1, dtype=np.int64)
        new[rows] = np.arange(len(rows))
        sel = new[self.sample] >= 0
        sample, step = new[self.sample[sel]], self.step[sel]
        order = np.argsort(sample * (int(step.max(initial=0)) + 1) + step, kind="stable")
        return FlatBoxes(self.boxes[sel][order], sample[order], step[order], len(rows))

    def as_lists(self, t: int) -> List[List[np.ndarray]]:
        """N lists of T (M, 7) arrays."""
        order = np.argsort(self.sample * t + self.step, kind="stable")
        bounds = np.searchsorted((self.sample * t + self.step)[order], np.arange(self.num_samples * t + 1))
        boxes = self.boxes[order]
        return [[boxes[bounds[i * t + s]:bounds[i * t + s + 1]] for s in range(t)] for i in range(self.num_samples)]


def flatten_boxes(future_boxes: "Sequence[Sequence[Any]] | FlatBoxes", n: int, t: int
                  ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stack N lists of T (M, 7) arrays (or take a :class:`FlatBoxes`) into (B, 7) boxes with their sample and step
    indices, sample-major."""
    if isinstance(future_boxes, FlatBoxes):
        fb = future_boxes
        check_input(fb.num_samples == n, "future_boxes", f"boxes of N={n} samples", f"{fb.num_samples} samples")
        b = np.asarray(fb.boxes)
        check_input(b.ndim == 2 and b.shape[1] == 7, "future_boxes.boxes", "(B, 7) [x, y, z, l, w, h, yaw]",
                    b.shape)
        sample, step = np.asarray(fb.sample, dtype=np.int64), np.asarray(fb.step, dtype=np.int64)
        check_input(sample.shape == step.shape == (len(b),), "future_boxes.sample / step", f"({len(b)},) each",
                    (sample.shape, step.shape))
        ok = (sample >= 0) & (sample < n) & (step >= 0) & (step < t)
        check_input(bool(ok.all()), "future_boxes.sample / step", f"indices in [0, {n}) / [0, {t})",
                    f"{int((~ok).sum())} out of range")
        b = b if b.dtype in (np.float32, np.float64) else b.astype(np.float64)
        order = np.argsort(sample * t + step, kind="stable")
        return b[order], sample[order], step[order]
    check_input(len(future_boxes) == n, "future_boxes", f"a list of N={n} lists", f"length {len(future_boxes)}")
    if all(len(per) == t for per in future_boxes):  # fast path: every step an (M, 7) float array
        arrays = [b for per in future_boxes for b in per]
        if all(isinstance(b, np.ndarray) and b.ndim == 2 and b.shape[1] == 7 and b.dtype in (np.float32, np.float64)
               for b in arrays):
            counts = np.fromiter((len(b) for b in arrays), dtype=np.int64, count=len(arrays))
            # as the general path: an empty step counts as float64 (np.zeros((0, 7)))
            dtype = np.result_type(*{a.dtype if a.size else np.dtype(np.float64) for a in arrays}) if arrays \
                else np.float64
            slot = np.repeat(np.arange(n * t), counts)
            boxes = np.concatenate(arrays).astype(dtype, copy=False) if arrays else np.zeros((0, 7))
            return boxes, slot // t, slot % t
    arrays, counts = [], []
    for i, per_sample in enumerate(future_boxes):
        check_input(len(per_sample) == t, f"future_boxes[{i}]", f"T={t} arrays of shape (M, 7)",
                    f"{len(per_sample)} arrays")
        for s, b in enumerate(per_sample):
            b = b.detach().cpu().numpy() if isinstance(b, torch.Tensor) else np.asarray(b)
            b = b.reshape(-1, b.shape[-1]) if b.size else np.zeros((0, 7))
            check_input(b.shape[1] == 7, f"future_boxes[{i}][{s}]", "(M, 7) [x, y, z, l, w, h, yaw]", b.shape)
            arrays.append(b)
            counts.append(len(b))
    if not arrays:
        return np.zeros((0, 7)), np.zeros(0, int), np.zeros(0, int)
    dtype = np.result_type(*[a.dtype for a in arrays]) if arrays else np.float64
    dtype = dtype if dtype in (np.float32, np.float64) else np.float64
    slot = np.repeat(np.arange(n * t), counts)  # sample-major, as the loops above visit them
    return np.concatenate(arrays).astype(dtype, copy=False), slot // t, slot % t


# ----------------------------------------------------------------------------------------------- yaw rules
def atan2_scalar_path(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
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
        yaw[:, :-1] = atan2_scalar_path(d[..., 1], d[..., 0])
    last = cat[:, -1] - cat[:, -2]
    yaw[:, -1] = atan2_scalar_path(last[:, 1], last[:, 0])
    still = torch.linalg.norm(traj[:, -1] - traj[:, 0], dim=-1) < 0.5
    yaw[still] = traj.new_ones(()) * np.pi / 2
    return yaw


def segment_heading(traj: torch.Tensor, min_step: float = 1.0) -> torch.Tensor:
    """BEV-Planner's footprint heading: atan2 of the segment from the previous waypoint (the origin for step 1),
    0 (straight ahead) where that segment is shorter than ``min_step`` m. (N, T, 2) -> (N, T), traj dtype."""
    n = traj.shape[0]
    cat = torch.cat([traj.new_zeros((n, 1, 2)), traj], dim=1)
    delta = cat[:, 1:] - cat[:, :-1]
    ang = atan2_scalar_path(delta[..., 1], delta[..., 0])
    slow = torch.linalg.norm(delta, dim=-1) < min_step
    return torch.where(slow, torch.zeros_like(ang), ang)


# --------------------------------------------------------------------------------------------- box corners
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


def segments_any(flags: np.ndarray, owner: np.ndarray, size: int) -> np.ndarray:
    """OR-reduce per-pair flags into ``size`` buckets."""
    out = np.zeros(size, dtype=bool)
    out[owner[flags]] = True
    return out


# ------------------------------------------------------------------------------------ box-polygon test
def ego_boxes(traj: torch.Tensor, card: PlanningProtocol) -> np.ndarray:
    """(N, T, 2) lidar-frame waypoints -> (N*T, 7) ego boxes [x, y, z, l, w, h, yaw] (traj dtype).

    The yaw follows the card's ``yaw_rule`` ("sparsedrive_central_diff": :func:`sparsedrive_yaw`; "none": pi/2,
    straight ahead); the centre is moved ``forward_offset`` m along that yaw (``offset_along_yaw``) or along +y.
    """
    n, t, _ = traj.shape
    if card.yaw_rule == "sparsedrive_central_diff":
        yaw = sparsedrive_yaw(traj)
    elif card.yaw_rule == "none":
        yaw = traj.new_full((n, t), np.pi / 2)
    else:
        raise card_error(card, "yaw_rule", '"sparsedrive_central_diff" or "none" for collision_test="box_polygon"')
    ego = traj.new_zeros((n, t, 7))
    ego[..., :2] = traj
    ego[..., 3:6] = ego.new_tensor([card.ego_length, card.ego_width, 1.56])
    ego[..., 6] = yaw
    if card.offset_along_yaw:
        ego[..., 0] += card.forward_offset * torch.cos(ego[..., 6])
        ego[..., 1] += card.forward_offset * torch.sin(ego[..., 6])
    else:
        ego[..., 1] += card.forward_offset
    return ego.reshape(n * t, 7).numpy()


def box_collisions(traj: torch.Tensor, boxes: np.ndarray, owner: np.ndarray, card: PlanningProtocol) -> np.ndarray:
    """Box-polygon collision: ego polygon ``intersects`` any obstacle polygon (touching counts). -> (N, T) bool.

    ``boxes`` (B, 7) with ``owner`` (B,) = sample * T + step.
    """
    n, t, _ = traj.shape
    ego = ego_boxes(traj, card)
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
        verdict = quad_overlap(ego_c, box_c)  # clear cases by separating axes, the rest by shapely
        unsure = np.nonzero(verdict == 0)[0]
        hit[idx] = verdict > 0
        if len(unsure):
            hit[idx[unsure]] = shapely.intersects(shapely.polygons(ego_c[unsure]), shapely.polygons(box_c[unsure]))
    return segments_any(hit, owner, n * t).reshape(n, t)


def quad_overlap(a: np.ndarray, b: np.ndarray, margin: float = 1e-6) -> np.ndarray:
    """Separating-axis verdict for pairs of convex quadrilaterals (P, 4, 2): 1 = they overlap by more than
    ``margin`` (m) along every edge normal of both (so ``shapely.intersects`` is True), -1 = an edge normal
    separates them by more than ``margin`` (False), 0 = closer to touching than that, or a degenerate edge
    (decided by shapely). -> (P,) int8. The margin dwarfs the float64 rounding of the projections (~1e-13 m)."""
    out = np.zeros(len(a), dtype=np.int8)
    overlap_all = np.ones(len(a), dtype=bool)
    separated = np.zeros(len(a), dtype=bool)
    degenerate = np.zeros(len(a), dtype=bool)
    for quad in (a, b):
        for k in range(4):
            edge = quad[:, (k + 1) % 4] - quad[:, k]
            length = np.hypot(edge[:, 0], edge[:, 1])
            degenerate |= length < 1e-6
            nx, ny = -edge[:, 1] / np.maximum(length, 1e-300), edge[:, 0] / np.maximum(length, 1e-300)
            pa = a[..., 0] * nx[:, None] + a[..., 1] * ny[:, None]
            pb = b[..., 0] * nx[:, None] + b[..., 1] * ny[:, None]
            lo_a, hi_a, lo_b, hi_b = pa.min(1), pa.max(1), pb.min(1), pb.max(1)
            separated |= (hi_a < lo_b - margin) | (hi_b < lo_a - margin)
            overlap_all &= np.minimum(hi_a, hi_b) - np.maximum(lo_a, lo_b) > margin
    out[overlap_all & ~degenerate] = 1
    out[separated & ~degenerate] = -1
    return out


# ------------------------------------------------------------------------- lidar -> ego (BEV-Planner frames)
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


def lidar_to_grid_xy(xy: torch.Tensor, card: PlanningProtocol, lidar2ego: Optional[np.ndarray] = None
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


def boxes_to_ego(boxes: np.ndarray, lidar2ego: np.ndarray) -> np.ndarray:
    """Lidar-frame boxes (B, 7) [x, y, z, l, w, h, yaw] -> ego frame with each box's own transform (B, 4, 4).

    Centres: p_e = R p + t (3-D). Yaw: the heading (cos, sin), a horizontal direction, mapped by
    :func:`waypoint_axes` (exact for upright boxes: nuScenes annotations and ego poses are yaw-only), then atan2.
    """
    out = np.array(boxes, dtype=np.float64)
    out[:, :3] = np.einsum("bij,bj->bi", lidar2ego[:, :3, :3], out[:, :3]) + lidar2ego[:, :3, 3]
    heading = np.einsum("bij,bj->bi", waypoint_axes(lidar2ego), np.stack([np.cos(out[:, 6]), np.sin(out[:, 6])], -1))
    out[:, 6] = np.arctan2(heading[:, 1], heading[:, 0])
    return out


def nominal_lidar_to_ego(points: np.ndarray, card: PlanningProtocol) -> np.ndarray:
    """(..., 2) lidar-frame positions (box corners, boundary points) -> BEV-Planner's ego frame under the nominal
    calibration: (x_e, y_e) = (y + obstacle_forward_shift, -x)."""
    return np.stack([points[..., 1] + card.obstacle_forward_shift, -points[..., 0]], axis=-1)


def points_to_ego(points: np.ndarray, lidar2ego: np.ndarray) -> np.ndarray:
    """2-D lidar-frame map points (P, 2) -> ego frame with one (4, 4) transform: p_e = Rot(heading) p + t_xy.

    ddeval's map polylines (``map_annos``) are the global map turned by the lidar's heading (tilt ignored), so the
    exact ego-frame counterpart is the rotation by the calibration's heading atan2(R[1, 0], R[0, 0]) plus t_xy.
    """
    yaw = np.arctan2(lidar2ego[1, 0], lidar2ego[0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * points[:, 0] - s * points[:, 1] + lidar2ego[0, 3],
                     s * points[:, 0] + c * points[:, 1] + lidar2ego[1, 3]], axis=-1)


# --------------------------------------------------------------------------------------- grid footprints
def grid_axes(card: PlanningProtocol) -> Tuple[Tuple[int, int], Tuple[int, int]]:
    """The card's ``grid_axes`` ("row=+y,col=-x") as ((row axis, row sign), (col axis, col sign)); axis 0 = x,
    1 = y of the protocol frame."""
    try:
        parts = dict(p.split("=") for p in card.grid_axes.split(","))
        out = tuple(("xy".index(parts[k][1]), -1 if parts[k][0] == "-" else 1) for k in ("row", "col"))
        if parts["row"][0] not in "+-" or parts["col"][0] not in "+-" or len(parts) != 2:
            raise ValueError
    except (ValueError, KeyError, IndexError):
        raise card_error(card, "grid_axes", '"row=<+|-><x|y>,col=<+|-><x|y>"') from None
    return out  # type: ignore[return-value]


def footprint_cells(card: PlanningProtocol) -> np.ndarray:
    """Integer (fwd, lat) pixel coordinates strictly inside the axis-aligned footprint (skimage.draw.polygon)."""
    bx = float(np.float32(-card.grid_bound + card.grid_res / 2))
    dx = float(np.float32(card.grid_res))
    fwd = np.array([-card.ego_length / 2 + card.forward_offset, card.ego_length / 2 + card.forward_offset])
    lat = np.array([-card.ego_width / 2, card.ego_width / 2])
    f_px, l_px = (fwd - bx) / dx, (lat - bx) / dx
    if any(np.any(v == np.round(v)) for v in (f_px, l_px)):
        raise card_error(card, "forward_offset", "a footprint whose edges do not fall on integer pixels "
                         "(skimage.draw.polygon's rule is ambiguous there)")
    rows = np.arange(int(np.ceil(f_px[0])), int(np.floor(f_px[1])) + 1)
    cols = np.arange(int(np.ceil(l_px[0])), int(np.floor(l_px[1])) + 1)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    return np.stack([rr.ravel(), cc.ravel()], axis=-1)  # (K, 2)


def rotated_footprint_cells(traj: torch.Tensor, card: PlanningProtocol) -> np.ndarray:
    """BEV-Planner footprint cell offsets per step, rotated by :func:`segment_heading`. -> (N, T, K, 2) (x, y)."""
    rc = footprint_cells(card)
    ratio = np.float32(-card.grid_bound + card.grid_res / 2) / np.float32(card.grid_res)  # float32, as bx/dx
    rc_ori = rc + ratio
    ang = segment_heading(traj)
    s, c = torch.sin(-ang).to(torch.float32), torch.cos(-ang).to(torch.float32)
    rot = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2).numpy()  # (N, T, 2, 2)
    out = rc_ori[None, None] @ rot  # (N, T, K, 2)
    out -= ratio
    return np.rint(out, out=out).astype(np.int32)


def footprint_indices(xy: torch.Tensor, card: PlanningProtocol) -> Tuple[np.ndarray, np.ndarray]:
    """(row, col) grid indices of every footprint cell at every step, clipped to the grid. -> 2 x (N, T, K).

    ``xy`` (N, T, 2): trajectories already in the protocol frame (:func:`lidar_to_grid_xy`). ``yaw_rule``:
    "none" = the axis-aligned cells (row source = the ``grid_axes`` row axis, mirrored as ``footprint_rows`` says),
    "bevplanner_segment" = the cells rotated by the segment heading (its offset turning with it).
    """
    size = card.grid_size
    dx = torch.tensor(card.grid_res, dtype=torch.float32)
    (ra, rs), (ca, cs) = grid_axes(card)
    if card.yaw_rule == "bevplanner_segment":
        if not card.offset_along_yaw or rs < 0 or cs < 0:
            raise card_error(card, "offset_along_yaw", "True with positive grid axes for the rotated footprint")
        cells = rotated_footprint_cells(xy, card)  # (N, T, K, 2) int (x, y) offsets
        # int(float32 waypoint / dx + cell) clipped to the grid = clip(floor(waypoint / dx) + cell): the float64 sum
        # is exact, truncation equals floor where the sum is >= 0, and both clip to 0 where it is negative
        base = np.floor((xy / dx).numpy().astype(np.float64)).astype(np.int64)[:, :, None, :]
        r = np.clip(base[..., ra] + cells[..., ra], 0, size - 1)
        c = np.clip(base[..., ca] + cells[..., ca], 0, size - 1)
        return r, c
    if card.yaw_rule != "none":
        raise card_error(card, "yaw_rule", '"none" or "bevplanner_segment" for collision_test="grid_footprint"')
    rc = footprint_cells(card)[None, None]
    if card.footprint_rows == "stp3":
        fwd_lat = torch.stack([rs * xy[..., ra], cs * xy[..., ca]], dim=-1)
    elif card.footprint_rows == "vad":
        fwd_lat = torch.stack([xy[..., ra], cs * xy[..., ca]], dim=-1)
    else:
        raise card_error(card, "footprint_rows", '"stp3" or "vad"')
    px = (fwd_lat / dx).numpy()[:, :, None, :] + rc
    r = (size - px[..., 0]).astype(np.int32) if card.footprint_rows == "vad" else px[..., 0].astype(np.int32)
    c = px[..., 1].astype(np.int32)
    return np.clip(r, 0, size - 1), np.clip(c, 0, size - 1)


def point_indices(xy: torch.Tensor, card: PlanningProtocol) -> Tuple[np.ndarray, np.ndarray]:
    """(row, col) of the centre-point check (``obj_col``), unclipped, in the traj dtype arithmetic. -> 2 x (N, T).

    ``xy`` (N, T, 2): trajectories already in the protocol frame. ``point_lookup``: "stp3" / "bevplanner" =
    trunc((s v - bx) / res) on the ``grid_axes`` axes; "vad_bug" = the same with -bx/2 in place of -bx.
    """
    bx = torch.tensor(-card.grid_bound + card.grid_res / 2, dtype=torch.float32)
    dx = torch.tensor(card.grid_res, dtype=torch.float32)
    (ra, rs), (ca, cs) = grid_axes(card)
    row_src, col_src = rs * xy[..., ra], cs * xy[..., ca]
    if card.point_lookup in ("stp3", "bevplanner"):
        return ((row_src - bx) / dx).long().numpy(), ((col_src - bx) / dx).long().numpy()
    if card.point_lookup == "vad_bug":
        return ((-bx / 2 + row_src) / dx).long().numpy(), ((-bx / 2 + col_src) / dx).long().numpy()
    raise card_error(card, "point_lookup", '"stp3", "vad_bug" or "bevplanner"')
