"""Training / evaluation targets built from one info record (spec/data.md §1, §3.1, §3.2, §3.4, §3.5).

Frame: the current keyframe's LIDAR_TOP frame (x right, y forward, z up, metres) unless stated otherwise.

* detection: boxes with >= 1 lidar point (``num_lidar_pts > 0``), of the 10 classes, with centre distance
  sqrt(x² + y²) <= 55 m (inclusive); rows [x, y, z, l, w, h, yaw, vx, vy], NaN velocity -> 0, yaw wrapped into
  [-pi, pi) with the reference's ``yaw - floor(yaw / 2pi + 0.5) 2pi``; instance ids and agent futures filtered alike.
* agent futures: absolute positions = box centre + cumsum of the stored per-step offsets (12 steps, 0.5 s).
* ego future: absolute waypoints of the lidar origin = cumsum of the stored offsets (6 steps, 0.5 s); command index
  = argmax of the one-hot [right, left, straight] (derived from the GT future, an input at test time).
* map: every polyline of ``map_annos`` (label-dict order, then polyline order) resampled to 20 points at equal
  arc-length spacing, expanded to 38 = 2 (20 - 1) permutations (closed: 19 cyclic shifts x 2 directions, re-closed;
  open: the line and its reverse, then 36 rows of 1e5).
* depth: lidar points projected into each augmented camera, nearest point per pixel, at several strides.
* fut_boxes: the planning evaluator's future boxes, moved into the current lidar frame.
"""
from __future__ import annotations

from typing import Any, Dict, List, Mapping, Sequence, Tuple

import numpy as np

from ddeval.errors import InputError
from ddeval.data.transforms import project_points
from ddeval.geometry import invert_transform, transform_boxes, transform_matrix
from ddeval.vocab import AGENT_STEPS, DETECTION_CLASSES, EGO_STEPS

#: Padding value of the unused permutation rows of open polylines (metres).
MAP_PAD = 1e5


def _fix() -> str:
    return "build the infos with `ddeval create-data` (or SparseDrive's converter); the test split has no gt_*"


def _field(info: Mapping[str, Any], key: str) -> Any:
    if key not in info:
        raise InputError(f"info {info.get('token', '?')}", f"a field {key!r}", f"keys {sorted(info)}", _fix())
    return info[key]


def lidar2global(info: Mapping[str, Any]) -> np.ndarray:
    """4 x 4 float64 lidar -> global of the keyframe: (ego -> global) @ (lidar -> ego)."""
    return (transform_matrix(info["ego2global_translation"], info["ego2global_rotation"])
            @ transform_matrix(info["lidar2ego_translation"], info["lidar2ego_rotation"]))


def wrap_yaw(yaw: np.ndarray) -> np.ndarray:
    """The reference's period limit: yaw - floor(yaw / 2 pi + 0.5) 2 pi, in [-pi, pi)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    return yaw - np.floor(yaw / (2 * np.pi) + 0.5) * (2 * np.pi)


# --------------------------------------------------------------------------------------------- boxes and agents


def class_labels(names: Sequence[str], classes: Sequence[str] = DETECTION_CLASSES) -> np.ndarray:
    """int64 (N,) label per name, -1 for names outside ``classes``."""
    index = {c: i for i, c in enumerate(classes)}
    return np.array([index.get(str(n), -1) for n in names], dtype=np.int64).reshape(-1)


def detection_targets(info: Mapping[str, Any], classes: Sequence[str] = DETECTION_CLASSES, range_m: float = 55.0,
                      with_velocity: bool = True) -> Dict[str, np.ndarray]:
    """Boxes, labels, instance ids and agent futures after the reference's filters.

    Returns (M = kept boxes):
        boxes float64 (M, 9) [x, y, z, l, w, h, yaw, vx, vy] (M, 7 without velocity), lidar frame, m, rad, m/s;
        labels int64 (M,); names (M,) str; instance_ids int64 (M,) (-1 if the info has none);
        agent_fut_offsets float32 (M, 12, 2) (stored per-step displacements); agent_fut_masks float32 (M, 12);
        agent_fut_trajs float32 (M, 12, 2) absolute future positions (centre + cumsum of the offsets).
    """
    boxes = np.asarray(_field(info, "gt_boxes"), dtype=np.float64).reshape(-1, 7)
    n = len(boxes)
    names = np.asarray(_field(info, "gt_names")).reshape(-1)
    keep = np.asarray(_field(info, "num_lidar_pts")).reshape(-1) > 0
    labels = class_labels(names.tolist(), classes)
    if with_velocity:
        vel = np.array(_field(info, "gt_velocity"), dtype=np.float64).reshape(n, 2)
        vel[np.isnan(vel[:, 0])] = 0.0
        boxes = np.concatenate([boxes, vel], axis=1)
    dist = np.hypot(boxes[:, 0], boxes[:, 1])
    keep &= (labels >= 0) & (dist <= range_m)
    out_boxes = boxes[keep].copy()
    out_boxes[:, 6] = wrap_yaw(out_boxes[:, 6])
    ids = np.asarray(info.get("instance_inds", np.full(n, -1)), dtype=np.int64).reshape(n)
    offsets = np.asarray(info.get("gt_agent_fut_trajs", np.zeros((n, AGENT_STEPS, 2))),
                         dtype=np.float32).reshape(n, -1, 2)[keep]
    masks = np.asarray(info.get("gt_agent_fut_masks", np.zeros((n, AGENT_STEPS))),
                       dtype=np.float32).reshape(n, -1)[keep]
    return {
        "boxes": out_boxes, "labels": labels[keep], "names": names[keep], "instance_ids": ids[keep],
        "agent_fut_offsets": offsets, "agent_fut_masks": masks,
        "agent_fut_trajs": agent_future_positions(offsets, out_boxes[:, :2]),
    }


def agent_future_positions(offsets: np.ndarray, centres_xy: np.ndarray) -> np.ndarray:
    """Absolute agent futures (M, T, 2) float32 = centre (M, 2) + cumsum of per-step offsets (M, T, 2) over T."""
    offsets = np.asarray(offsets, dtype=np.float64)
    return (np.cumsum(offsets, axis=1) + np.asarray(centres_xy, dtype=np.float64)[:, None, :]).astype(np.float32)


def ego_targets(info: Mapping[str, Any]) -> Dict[str, Any]:
    """Ego future and inputs: fut_trajs float32 (6, 2) absolute waypoints of the lidar origin (cumsum of the stored
    offsets), fut_masks float32 (6,), fut_cmd float32 (3,) one-hot [right, left, straight], command int (argmax),
    ego_status float32 (10,) (vehicle frame: accel 3, rotation rate 3, velocity 3, steering 1; zeros if absent)."""
    offsets = np.asarray(_field(info, "gt_ego_fut_trajs"), dtype=np.float64).reshape(EGO_STEPS, 2)
    cmd = np.asarray(_field(info, "gt_ego_fut_cmd"), dtype=np.float32).reshape(3)
    return {
        "fut_trajs": np.cumsum(offsets, axis=0).astype(np.float32),
        "fut_masks": np.asarray(_field(info, "gt_ego_fut_masks"), dtype=np.float32).reshape(EGO_STEPS),
        "fut_cmd": cmd,
        "command": int(np.argmax(cmd)),
        "ego_status": np.asarray(info.get("ego_status", np.zeros(10)), dtype=np.float32).reshape(10),
    }


def future_boxes(infos: Sequence[Mapping[str, Any]], index: int) -> List[np.ndarray]:
    """The planning evaluator's ``fut_boxes`` of ``infos[index]`` (infos sorted by timestamp).

    For t = 1 .. sum(gt_ego_fut_masks): the boxes of ``infos[index + t]`` (any class, >= 1 lidar point, no range
    filter), stopping at a scene change, moved into the current lidar frame (centres full 3-D, yaw via the rotated
    heading). Returns a list of <= 6 float64 (M_t, 7) [x, y, z, l, w, h, yaw].
    """
    info = infos[index]
    n = int(np.asarray(_field(info, "gt_ego_fut_masks")).sum())
    g2l = invert_transform(lidar2global(info))
    out = []
    for t in range(1, n + 1):
        if index + t >= len(infos) or infos[index + t]["scene_token"] != info["scene_token"]:
            break
        fut = infos[index + t]
        boxes = np.asarray(fut["gt_boxes"], dtype=np.float64).reshape(-1, 7)[np.asarray(fut["num_lidar_pts"]) > 0]
        out.append(transform_boxes(boxes, g2l @ lidar2global(fut)))
    return out


def rotate_targets_z(angle: float, boxes: np.ndarray, agent_fut_trajs: np.ndarray,
                     agent_fut_offsets: np.ndarray, ego_fut_trajs: np.ndarray,
                     map_pts: np.ndarray) -> Tuple[np.ndarray, ...]:
    """Rotate lidar-frame targets about +z by ``angle`` rad (the 3-D rotation augmentation; the reference rotates
    only the boxes, and its shipped range is [0, 0]). Returns new arrays in the input order; map padding kept."""
    c, s = np.cos(angle), np.sin(angle)
    r2 = np.array([[c, -s], [s, c]])
    boxes = boxes.copy()
    boxes[:, :2] = boxes[:, :2] @ r2.T
    boxes[:, 6] = wrap_yaw(boxes[:, 6] + angle)
    if boxes.shape[1] > 7:
        boxes[:, 7:9] = boxes[:, 7:9] @ r2.T
    rot = lambda a: (np.asarray(a, dtype=np.float64) @ r2.T).astype(np.float32)  # noqa: E731
    pad = map_pts >= MAP_PAD * 0.5
    map_out = np.where(pad, map_pts, rot(map_pts)).astype(np.float32)
    return boxes, rot(agent_fut_trajs), rot(agent_fut_offsets), rot(ego_fut_trajs), map_out


# ------------------------------------------------------------------------------------------------------------ map


def resample_polyline(line: np.ndarray, num: int = 20) -> np.ndarray:
    """Points at ``linspace(0, length, num)`` arc-length positions along a polyline (both ends included), as
    shapely's ``LineString.interpolate``; (n, 2+) -> float64 (num, 2). A zero-length line repeats its first point."""
    pts = np.asarray(line, dtype=np.float64)[:, :2]
    if len(pts) == 0:
        raise InputError("map polyline", "at least one vertex", "an empty array", _fix())
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 0])
    pts, seg = pts[keep], seg[seg > 0]
    if len(pts) == 1:
        return np.repeat(pts, num, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    d = np.linspace(0.0, cum[-1], num)
    return np.stack([np.interp(d, cum, pts[:, 0]), np.interp(d, cum, pts[:, 1])], axis=1)


def permute_polyline(points: np.ndarray, padding: float = MAP_PAD) -> np.ndarray:
    """All equivalent orderings of a resampled polyline (P, 2) -> float64 (2 (P - 1), P, 2).

    Closed (first ~ last within 1e-3): the P - 1 distinct points cyclically shifted by 0 .. P - 2, then the same
    for the reversed order, each re-closed by repeating its first point. Open: the line, its reverse, then
    2 (P - 1) - 2 rows of ``padding``.
    """
    pts = np.asarray(points, dtype=np.float64)
    p = len(pts)
    out = np.full((2 * (p - 1), p, pts.shape[1]), padding, dtype=np.float64)
    if np.allclose(pts[0], pts[-1], atol=1e-3):
        ring = pts[:-1]
        shifts = np.arange(p - 1)
        for k, base in enumerate((ring, ring[::-1])):
            idx = (np.arange(p - 1)[None, :] - shifts[:, None]) % (p - 1)  # roll by shift
            rolled = base[idx]
            out[k * (p - 1):(k + 1) * (p - 1), :-1] = rolled
            out[k * (p - 1):(k + 1) * (p - 1), -1] = rolled[:, 0]
    else:
        out[0], out[1] = pts, pts[::-1]
    return out


def map_targets(map_annos: Mapping[int, Sequence[np.ndarray]], sample_num: int = 20,
                permute: bool = True) -> Tuple[np.ndarray, np.ndarray]:
    """Vectorised map GT of one sample.

    Args:
        map_annos: {label: [polyline (n_i, 2) lidar frame, m]} (the info's ``map_annos``; dict order kept).
        sample_num: points per polyline.
        permute: expand to the 2 (sample_num - 1) permutations.

    Returns:
        labels int64 (K,) and points float32 (K, 2 (sample_num - 1), sample_num, 2) if ``permute`` else
        (K, sample_num, 2).
    """
    labels, pts = [], []
    for label, lines in map_annos.items():
        for line in lines:
            if len(line) < 2:
                continue  # not a LineString
            p = resample_polyline(line, sample_num)
            pts.append(permute_polyline(p) if permute else p)
            labels.append(int(label))
    shape = (2 * (sample_num - 1), sample_num, 2) if permute else (sample_num, 2)
    arr = np.stack(pts).astype(np.float32) if pts else np.zeros((0,) + shape, dtype=np.float32)
    return np.asarray(labels, dtype=np.int64), arr


# ---------------------------------------------------------------------------------------------------------- depth


def load_points(path: str, load_dim: int = 5) -> np.ndarray:
    """A nuScenes ``.pcd.bin`` point file -> float32 (N, load_dim) [x, y, z, intensity, ring], lidar frame."""
    try:
        raw = np.fromfile(path, dtype=np.float32)
    except OSError as exc:
        raise InputError(f"lidar file {path}", "a readable .pcd.bin", str(exc),
                         "check the dataroot (DatasetConfig.data_root remaps the paths stored in the infos)")
    if raw.size % load_dim:
        raise InputError(f"lidar file {path}", f"float32 values in rows of {load_dim}", f"{raw.size} values")
    return raw.reshape(-1, load_dim)


def depth_maps(points: np.ndarray, projections: np.ndarray, image_hw: Tuple[int, int],
               downsample: Sequence[int] = (4, 8, 16), min_depth: float = 0.1,
               max_depth: float = 60.0) -> List[np.ndarray]:
    """Sparse depth targets from lidar points, per camera and stride (the reference's MultiScaleDepthMapGenerator).

    A point with camera depth d >= ``min_depth`` whose rounded pixel (U, V) = round(u), round(v) is inside the
    (H, W) image is written at (floor(V / s), floor(U / s)) of a stride-s map of size (int(H / s), int(W / s)),
    depth clipped to [min_depth, max_depth]; where several points share a cell the nearest wins; empty cells -1.

    Args:
        points: (N, 3+) lidar frame, metres.
        projections: (C, 4, 4) ``projection_mat`` of the augmented images.
        image_hw: (H, W) of the augmented images, pixels.

    Returns:
        one float32 (C, int(H / s), int(W / s)) per stride s.
    """
    h, w = image_hw
    uv, depth = project_points(projections, np.asarray(points)[:, :3])
    out = [np.full((len(projections), int(h / s), int(w / s)), -1.0, dtype=np.float32) for s in downsample]
    for c in range(len(projections)):
        ok = depth[c] >= min_depth
        u = np.round(uv[c, ok, 0]).astype(np.int64)  # numpy rounds half to even, as the reference
        v = np.round(uv[c, ok, 1]).astype(np.int64)
        d = np.clip(depth[c, ok], min_depth, max_depth).astype(np.float32)
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        u, v, d = u[inside], v[inside], d[inside]
        order = np.argsort(d, kind="stable")
        u, v, d = u[order], v[order], d[order]
        for j, s in enumerate(downsample):
            hs, ws = out[j].shape[1:]
            us, vs = u // s, v // s
            ok_s = (us < ws) & (vs < hs)
            flat = vs[ok_s] * ws + us[ok_s]
            cells, first = np.unique(flat, return_index=True)  # first occurrence = nearest point
            out[j][c].reshape(-1)[cells] = d[ok_s][first]
    return out
