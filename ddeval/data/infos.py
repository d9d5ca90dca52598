"""Per-sample info records in SparseDrive's schema (spec/data.md §1), built one scene at a time, plus the per-sample
ground truth that scoring needs (the GT cache, :mod:`ddeval.data.gt_cache`).

Frames (spec §0): "lidar" is the current keyframe's LIDAR_TOP frame (x right, y forward, z up, metres); "global" is
the map frame; "ego" the vehicle frame (x forward). Quaternions are [w, x, y, z]; timestamps integer microseconds.

Work is vectorised per scene: every annotation of a scene goes into one table (`AnnotationTable`) with its
prev / next rows, so velocities and 12-step future chains are array operations; boxes are moved into the lidar frame
once per sample; CAN-bus messages are read once per scene; map geometry comes from a per-location
:class:`ddeval.data.map_vectors.LocationMap`. What each field holds and how it is computed is SparseDrive's
converter behaviour (re-derived, not copied), including its numerical route where it matters:

* box yaw = pyquaternion's ``yaw_pitch_roll[0]`` of the box orientation in the lidar frame;
* agent futures take PredictHelper's route: <= 12 following annotations less than 6.15 s ahead, moved with a 2-D,
  yaw-only transform global -> agent -> lidar;
* the ego future is the lidar origin of the next 6 keyframes, exact 3-D transform into the current lidar frame.
"""
from __future__ import annotations

import os
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ddeval.data import bevplanner_map
from ddeval.data.map_vectors import lidar_map_pose
from ddeval.errors import InputError
from ddeval.geometry import (
    apply_transform, invert_transform, matrix_yaw, normalize_quat, pyquaternion_yaw, quat_conjugate,
    pose_matrix, quat_multiply, quat_to_matrix, rotation_2d, transform_boxes,
)
from ddeval.vocab import AGENT_STEPS, CAMERAS, CATEGORY_TO_CLASS, COMMANDS, EGO_STEPS, command_index

MAX_SWEEPS = 10
#: PredictHelper's time budget for 12 future annotations: 6 s plus its 0.15 s buffer (strict <).
AGENT_BUDGET_S = 6.0 + 0.15
#: box_velocity: maximum gap (s) for a one-sided difference; twice this for a centred one.
VELOCITY_MAX_GAP_S = 1.5


@dataclass
class SceneResult:
    """What one scene yields.

    Attributes:
        infos: (index of the sample in ``nusc.sample``, info record) per keyframe, in time order.
        gt: per keyframe a GT-cache record (see :func:`gt_record`, plus the ``fut_box*`` lists of
            :func:`future_box_fields`, ``bevplanner_boundaries`` / ``bevplanner_map_fallback``).
        warnings: human-readable notes (e.g. "no CAN bus data: ego_status is zeros").
    """

    infos: List[Tuple[int, Dict[str, Any]]] = field(default_factory=list)
    gt: List[Dict[str, Any]] = field(default_factory=list)
    warnings: List[str] = field(default_factory=list)


# -------------------------------------------------------------------------------------------------- annotations
class AnnotationTable:
    """All sample_annotation records of a scene as arrays, with row links.

    Attributes (R rows):
        tokens: list of R tokens; ``row`` maps token -> row.
        translation (R, 3) global centre, m; size (R, 3) nuScenes [w, l, h], m; rotation (R, 4) [w, x, y, z] global.
        timestamp (R,) int64 µs of the annotation's sample; prev / next (R,) int64 rows (-1: none).
        category (R,) raw category names; num_lidar_pts, num_radar_pts (R,) int64; visibility (R,) int64 nuScenes
        visibility bin 1..4 (1 = 0-40 % visible); instance_token list.
    """

    def __init__(self, nusc, tokens: Sequence[str]):
        self.tokens: List[str] = []
        self.row: Dict[str, int] = {}
        records: List[dict] = []
        queue = deque(tokens)
        while queue:  # closure over prev/next links (normally all inside the scene already)
            tok = queue.popleft()
            if tok in self.row:
                continue
            rec = nusc.get("sample_annotation", tok)
            self.row[tok] = len(self.tokens)
            self.tokens.append(tok)
            records.append(rec)
            queue += [rec[k] for k in ("prev", "next") if rec[k] and rec[k] not in self.row]
        self.translation = np.array([r["translation"] for r in records], dtype=np.float64).reshape(-1, 3)
        self.size = np.array([r["size"] for r in records], dtype=np.float64).reshape(-1, 3)
        self.rotation = np.array([r["rotation"] for r in records], dtype=np.float64).reshape(-1, 4)
        sample_ts: Dict[str, int] = {}
        for r in records:
            if r["sample_token"] not in sample_ts:
                sample_ts[r["sample_token"]] = nusc.get("sample", r["sample_token"])["timestamp"]
        self.timestamp = np.array([sample_ts[r["sample_token"]] for r in records], dtype=np.int64)
        self.prev = np.array([self.row[r["prev"]] if r["prev"] else -1 for r in records], dtype=np.int64)
        self.next = np.array([self.row[r["next"]] if r["next"] else -1 for r in records], dtype=np.int64)
        self.category = [r["category_name"] for r in records]
        self.num_lidar_pts = np.array([r["num_lidar_pts"] for r in records], dtype=np.int64)
        self.num_radar_pts = np.array([r["num_radar_pts"] for r in records], dtype=np.int64)
        self.visibility = np.array([_visibility_bin(r) for r in records], dtype=np.int64)
        self.instance_token = [r["instance_token"] for r in records]

    def velocities(self) -> np.ndarray:
        """Global velocity (R, 3) m/s of every row, as the devkit's ``box_velocity``: centred difference of the
        neighbouring annotations (or one-sided), NaN without neighbours or when the gap exceeds 1.5 s (3 s
        centred)."""
        rows = np.arange(len(self.tokens))
        has_prev, has_next = self.prev >= 0, self.next >= 0
        first = np.where(has_prev, self.prev, rows)
        last = np.where(has_next, self.next, rows)
        pos_diff = self.translation[last] - self.translation[first]
        time_diff = 1e-6 * self.timestamp[last] - 1e-6 * self.timestamp[first]
        max_gap = np.where(has_prev & has_next, 2 * VELOCITY_MAX_GAP_S, VELOCITY_MAX_GAP_S)
        bad = (~has_prev & ~has_next) | (time_diff > max_gap)
        with np.errstate(divide="ignore", invalid="ignore"):
            vel = pos_diff / time_diff[:, None]
        vel[bad] = np.nan
        return vel

    def future_rows(self, steps: int = AGENT_STEPS, budget_s: float = AGENT_BUDGET_S) -> Tuple[np.ndarray, np.ndarray]:
        """Rows of the next ``steps`` annotations of each row's instance (following ``next`` links) and their mask:
        valid while the link exists and the time ahead is < ``budget_s`` (PredictHelper's rule). (R, steps) each."""
        n = len(self.tokens)
        out = np.full((n, steps), -1, dtype=np.int64)
        cur = np.arange(n)
        for s in range(steps):
            cur = np.where(cur >= 0, self.next[np.maximum(cur, 0)], -1)
            out[:, s] = cur
        ahead = (self.timestamp[np.maximum(out, 0)] - self.timestamp[:, None]) / 1e6
        valid = np.logical_and.accumulate((out >= 0) & (np.abs(ahead) < budget_s), axis=1)
        return np.where(valid, out, -1), valid


# -------------------------------------------------------------------------------------------------------- poses
@dataclass(frozen=True)
class LidarFrame:
    """The LIDAR_TOP keyframe records of a sample and its 4 x 4 transforms (column vectors)."""

    sample_data: dict
    calibrated_sensor: dict
    ego_pose: dict
    lidar2ego: np.ndarray
    ego2global: np.ndarray
    lidar2global: np.ndarray
    global2lidar: np.ndarray


def lidar_frame(nusc, sample: dict) -> LidarFrame:
    """Poses of the sample's LIDAR_TOP keyframe."""
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    l2e = pose_matrix(cs["translation"], cs["rotation"])
    e2g = pose_matrix(pose["translation"], pose["rotation"])
    l2g = e2g @ l2e
    return LidarFrame(sd, cs, pose, l2e, e2g, l2g, invert_transform(l2g))


def sensor_entry(nusc, sd_token: str, frame: LidarFrame, sensor_type: str) -> Dict[str, Any]:
    """A camera or sweep entry (spec §1.3): poses of the sensor at its own timestamp and sensor -> current lidar.

    ``sensor2lidar_rotation`` (3, 3) / ``_translation`` (3,) satisfy p_lidar = R p_sensor + t and include the ego
    motion between the sensor's timestamp and the keyframe.
    """
    sd = nusc.get("sample_data", sd_token)
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    s2g = pose_matrix(pose["translation"], pose["rotation"]) @ pose_matrix(cs["translation"], cs["rotation"])
    s2l = frame.global2lidar @ s2g
    return {
        "data_path": os.path.join(nusc.dataroot, sd["filename"]),
        "type": sensor_type,
        "sample_data_token": sd["token"],
        "sensor2ego_translation": list(cs["translation"]),
        "sensor2ego_rotation": list(cs["rotation"]),
        "ego2global_translation": list(pose["translation"]),
        "ego2global_rotation": list(pose["rotation"]),
        "timestamp": sd["timestamp"],
        "sensor2lidar_rotation": s2l[:3, :3].copy(),
        "sensor2lidar_translation": s2l[:3, 3].copy(),
    }


def camera_entries(nusc, sample: dict, frame: LidarFrame) -> Dict[str, Dict[str, Any]]:
    """The 6 camera entries in :data:`CAMERAS` order, each with ``cam_intrinsic`` float64 (3, 3)."""
    cams = {}
    for cam in CAMERAS:
        if cam not in sample["data"]:
            raise InputError(f"sample {sample['token']}", f"a keyframe for each of {list(CAMERAS)}",
                             f"no {cam} (has {sorted(sample['data'])})", "check the sample_data table")
        entry = sensor_entry(nusc, sample["data"][cam], frame, cam)
        cs = nusc.get("calibrated_sensor", nusc.get("sample_data", sample["data"][cam])["calibrated_sensor_token"])
        entry["cam_intrinsic"] = np.array(cs["camera_intrinsic"], dtype=np.float64)
        cams[cam] = entry
    return cams


def sweep_entries(nusc, frame: LidarFrame, max_sweeps: int = MAX_SWEEPS) -> List[Dict[str, Any]]:
    """Up to ``max_sweeps`` earlier LIDAR_TOP sample_data (sweeps and earlier keyframes), newest first."""
    sweeps, sd = [], frame.sample_data
    while len(sweeps) < max_sweeps and sd["prev"]:
        sweeps.append(sensor_entry(nusc, sd["prev"], frame, "lidar"))
        sd = nusc.get("sample_data", sd["prev"])
    return sweeps


# ------------------------------------------------------------------------------------------------- ego / agents
def ego_future(lidar2global: np.ndarray, k: int, steps: int = EGO_STEPS) -> Tuple[np.ndarray, np.ndarray]:
    """Lidar-origin positions of keyframes k..k+steps in keyframe k's lidar frame, (steps + 1, 3) metres, and their
    mask (steps + 1,); past the scene end the last position is repeated with mask 0. ``lidar2global`` (K, 4, 4)."""
    n = len(lidar2global)
    idx = np.minimum(np.arange(k, k + steps + 1), n - 1)
    mask = (np.arange(k, k + steps + 1) < n).astype(np.float64)
    pos = apply_transform(invert_transform(lidar2global[k]), lidar2global[idx, :3, 3])
    return pos, mask


def driving_commands(lidar2global: List[np.ndarray], horizon: int = EGO_STEPS) -> List[str]:
    """Command name of each keyframe of one scene from its LIDAR_TOP -> global (4, 4) poses, in time order.

    The lateral x (lidar frame, right-positive) of the lidar origin ``horizon`` keyframes ahead (or at the last
    keyframe) decides it with :func:`ddeval.vocab.command_index`.
    """
    poses = np.asarray(lidar2global, dtype=np.float64).reshape(-1, 4, 4)
    ahead = poses[np.minimum(np.arange(len(poses)) + horizon, len(poses) - 1), :3, 3]  # (N, 3) global
    inv = invert_transform(poses)
    lateral = (ahead[:, None, :] @ np.swapaxes(inv[:, :3, :3], -1, -2))[:, 0, 0] + inv[:, 0, 3]  # (N,) lidar x
    return [COMMANDS[command_index(x)] for x in lateral.tolist()]


def agent_futures_lidar(fut_xy_global: np.ndarray, center_global: np.ndarray, yaw_global: np.ndarray,
                        center_lidar: np.ndarray, yaw_lidar: np.ndarray) -> np.ndarray:
    """PredictHelper's 2-D route for future positions: global -> agent frame (yaw-only, agent heading along +y)
    -> lidar frame using the box pose in the lidar frame.

    Args:
        fut_xy_global: (N, T, 2) future centres, global, m.
        center_global / center_lidar: (N, 2+) current centres; yaw_global / yaw_lidar: (N,) current headings (rad).
    Returns:
        (N, T, 2) future positions in the lidar frame, m.
    """
    to_agent = rotation_2d(np.pi / 2 + np.sign(-yaw_global) * np.abs(yaw_global))  # devkit's angle_of_rotation
    to_lidar = rotation_2d(-(np.pi / 2 + np.sign(-yaw_lidar) * np.abs(yaw_lidar)))
    local = np.einsum("nij,ntj->nti", to_agent, fut_xy_global - center_global[:, None, :2])
    return np.einsum("nij,ntj->nti", to_lidar, local) + center_lidar[:, None, :2]


def ego_status_for_scene(canbus, scene_name: str, timestamps: np.ndarray) -> Tuple[np.ndarray, Optional[str]]:
    """``ego_status`` (K, 10) float32 for keyframe timestamps (K,) µs: nearest CAN ``pose`` message's accel (3),
    rotation_rate (3), vel (3) (vehicle frame) and nearest ``steeranglefeedback`` value (rad, left +); the later
    message wins a tie. On any failure (blacklisted scene, missing files, bad name) zeros and a warning."""
    try:
        pose = canbus.get_messages(scene_name, "pose", print_warnings=False)
        steer = canbus.get_messages(scene_name, "steeranglefeedback", print_warnings=False)
        if len(pose) == 0 or len(steer) == 0:
            raise ValueError("empty pose or steeranglefeedback messages")
        pi = nearest_message(np.array([m["utime"] for m in pose], dtype=np.int64), timestamps)
        si = nearest_message(np.array([m["utime"] for m in steer], dtype=np.int64), timestamps)
        rows = [list(pose[i]["accel"]) + list(pose[i]["rotation_rate"]) + list(pose[i]["vel"]) + [steer[j]["value"]]
                for i, j in zip(pi, si)]
        return np.array(rows, dtype=np.float32).reshape(-1, 10), None
    except Exception as exc:  # SparseDrive swallows every failure here; we do too, but say so
        return np.zeros((len(timestamps), 10), dtype=np.float32), f"{scene_name}: {type(exc).__name__}: {exc}"


def nearest_message(utimes: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index of the nearest of sorted ``utimes`` (M,) for each of ``t`` (K,); ties go to the later message."""
    i = np.searchsorted(utimes, t)
    lo = np.maximum(i - 1, 0)
    hi = np.minimum(i, len(utimes) - 1)
    take_lo = (i == len(utimes)) | ((i > 0) & (t - utimes[lo] < utimes[hi] - t))
    return np.where(take_lo, lo, hi)


# --------------------------------------------------------------------------------------------------------- scene
def scene_samples(nusc, scene: dict) -> List[dict]:
    """The scene's sample records in time order (following ``next`` links)."""
    out, token = [], scene["first_sample_token"]
    while token:
        sample = nusc.get("sample", token)
        out.append(sample)
        token = sample["next"]
    return out


def build_scene(nusc, scene_token: str, map_for: Callable[[str], Any], canbus,
                check_files: bool = True) -> SceneResult:
    """Info records and GT-cache records of every keyframe of a scene.

    Args:
        nusc: a loaded ``nuscenes.nuscenes.NuScenes``.
        scene_token: the scene.
        map_for: location -> :class:`ddeval.data.map_vectors.LocationMap`.
        canbus: ``nuscenes.can_bus.can_bus_api.NuScenesCanBus``.
        check_files: require every keyframe LIDAR_TOP file to exist (SparseDrive does).
    """
    scene = nusc.get("scene", scene_token)
    location = nusc.get("log", scene["log_token"])["location"]
    samples = scene_samples(nusc, scene)
    frames = [lidar_frame(nusc, s) for s in samples]
    l2g = np.stack([f.lidar2global for f in frames])
    table = AnnotationTable(nusc, [t for s in samples for t in s["anns"]])
    velocity_global = table.velocities()
    fut_rows, fut_valid = table.future_rows()
    timestamps = np.array([s["timestamp"] for s in samples], dtype=np.int64)
    ego_status, warning = ego_status_for_scene(canbus, scene["name"], timestamps)
    result = SceneResult(warnings=[f"no CAN bus data, ego_status set to zeros ({warning})"] if warning else [])
    location_map = map_for(location)

    for k, (sample, frame) in enumerate(zip(samples, frames)):
        info, agent_gt = sample_info(nusc, sample, frame, location, location_map, table, velocity_global,
                                     fut_rows, fut_valid, l2g, k, ego_status[k], check_files)
        result.infos.append((nusc.getind("sample", sample["token"]), info))
        record = gt_record(info, agent_gt, scene["name"], l2g, k)
        record["bevplanner_boundaries"], record["bevplanner_map_fallback"] = bevplanner_map.sample_boundaries(
            map_for, location, frame.ego_pose["translation"], frame.ego_pose["rotation"])
        result.gt.append(record)
    boxes = [i["gt_boxes"] for _, i in result.infos]
    per_frame = {"fut_box_names": [i["gt_names"] for _, i in result.infos],
                 "fut_box_num_lidar_pts": [np.asarray(i["num_lidar_pts"], dtype=np.int64) for _, i in result.infos],
                 "fut_box_num_radar_pts": [np.asarray(i["num_radar_pts"], dtype=np.int64) for _, i in result.infos],
                 "fut_box_instance": [np.asarray(i["instance_inds"], dtype=np.int64).reshape(-1)
                                      for _, i in result.infos]}
    quats = [normalize_quat(table.rotation[[table.row[t] for t in s["anns"]]].reshape(-1, 4)) for s in samples]
    for k, rec in enumerate(result.gt):
        rec.update(future_box_fields(l2g, k, int(rec["ego_fut_mask"].sum()), boxes, per_frame))
        rec["fut_box_heading"] = future_box_heading(quats, k, len(rec["fut_boxes"]), frames[k])
    return result


def sample_info(nusc, sample: dict, frame: LidarFrame, location: str, location_map: Any, table: AnnotationTable,
                velocity_global: np.ndarray, fut_rows: np.ndarray, fut_valid: np.ndarray, lidar2global: np.ndarray,
                k: int, ego_status: np.ndarray, check_files: bool = True
                ) -> Tuple[Dict[str, Any], Dict[str, np.ndarray]]:
    """The info record of keyframe k of a scene (SparseDrive's key order) and the agents' extra GT-cache fields
    (``agent_fut`` (N, 12, 2), ``agent_fut_yaw`` (N, 12), ``agent_global_xy`` (N, 2), ``agent_visibility`` (N,),
    see :func:`_agents`).
    ``lidar2global`` (K, 4, 4) holds the scene's keyframe poses."""
    info = _base_info(nusc, sample, frame, location, check_files)
    info["map_annos"] = location_map.annos(*lidar_map_pose(
        frame.calibrated_sensor["translation"], frame.calibrated_sensor["rotation"],
        frame.ego_pose["translation"], frame.ego_pose["rotation"]))
    info["cams"] = camera_entries(nusc, sample, frame)
    info["sweeps"] = sweep_entries(nusc, frame)
    rows = np.array([table.row[t] for t in sample["anns"]], dtype=np.int64)
    agents = _agents(nusc, table, rows, frame, velocity_global, fut_rows, fut_valid)
    info.update(agents["info"])
    pos, mask = ego_future(lidar2global, k)
    cmd = command_index(pos[-1, 0])
    info["gt_ego_fut_trajs"] = (pos[1:] - pos[:-1])[:, :2].astype(np.float32)
    info["gt_ego_fut_masks"] = mask[1:].astype(np.float32)
    info["gt_ego_fut_cmd"] = np.eye(3, dtype=np.float32)[cmd]
    info["ego_status"] = np.asarray(ego_status, dtype=np.float32).copy()
    return info, agents["gt"]


def gt_record(info: Dict[str, Any], agent_gt: Dict[str, np.ndarray], scene_name: str, lidar2global: np.ndarray,
              k: int) -> Dict[str, Any]:
    """The GT-cache record of keyframe k (see :mod:`ddeval.data.gt_cache`), without ``fut_boxes`` (added once
    the whole scene is built) and BEV-Planner's boundaries (added by :func:`build_scene`). Ego waypoints are
    absolute, float64, lidar frame. ``agent_gt``: the extra agent fields of :func:`_agents` (lidar-frame futures
    and future yaw, global centres)."""
    pos, mask = ego_future(lidar2global, k)
    return {
        "token": info["token"], "scene_token": info["scene_token"], "scene_name": scene_name,
        "timestamp": int(info["timestamp"]), "ego_fut": pos[1:, :2].copy(), "ego_fut_mask": mask[1:] > 0,
        "command": int(np.argmax(info["gt_ego_fut_cmd"])), "agent_boxes": info["gt_boxes"],
        "agent_names": info["gt_names"], "agent_num_lidar_pts": info["num_lidar_pts"],
        "agent_num_radar_pts": info["num_radar_pts"],
        "agent_instance": np.asarray(info["instance_inds"], dtype=np.int64).reshape(-1),
        "agent_visibility": agent_gt["agent_visibility"], "agent_fut": agent_gt["agent_fut"],
        "agent_fut_mask": info["gt_agent_fut_masks"] > 0, "agent_fut_yaw": agent_gt["agent_fut_yaw"],
        "agent_global_xy": agent_gt["agent_global_xy"],
        "ego_global_xy": np.asarray(info["ego2global_translation"][:2], dtype=np.float64),
        "lidar2ego_translation": np.asarray(info["lidar2ego_translation"], dtype=np.float64),
        "lidar2ego_rotation": np.asarray(info["lidar2ego_rotation"], dtype=np.float64),
        "ped_crossings": info["map_annos"][0], "boundaries": info["map_annos"][2], "dividers": info["map_annos"][1],
    }


def future_box_fields(lidar2global: np.ndarray, k: int, n: int, boxes: Sequence[np.ndarray],
                      per_frame: Dict[str, Sequence[np.ndarray]]) -> Dict[str, List[np.ndarray]]:
    """The GT cache's future boxes of keyframe k: for t = 1..n **every** annotation of keyframe k + t (any class,
    any number of points, no range filter) moved into keyframe k's lidar frame, with its per-box fields.

    Each protocol picks its own obstacles from them when scoring (:func:`ddeval.metrics.protocols.select_obstacles`:
    SparseDrive's >= 1 lidar point, BEV-Planner's lidar + radar > 0, ...).

    Args:
        lidar2global: (K, 4, 4) the scene's keyframe LIDAR_TOP poses.
        k, n: the keyframe and its number of future steps (the ego mask sum); steps past the scene end are dropped.
        boxes: per keyframe (M, 7) ``gt_boxes`` (own lidar frame).
        per_frame: name -> per keyframe (M,) arrays aligned with ``boxes`` (names, point counts, instance ids).

    Returns:
        ``{"fut_boxes": n float64 (M_t, 7) arrays, <name>: n (M_t,) arrays for each key of per_frame}``.
    """
    g2l_k = invert_transform(lidar2global[k])
    steps = [t for t in range(1, n + 1) if k + t < len(boxes)]
    out: Dict[str, List[np.ndarray]] = {
        "fut_boxes": [transform_boxes(boxes[k + t], g2l_k @ lidar2global[k + t]) for t in steps]}
    for key, frames in per_frame.items():
        out[key] = [np.asarray(frames[k + t]) for t in steps]
    return out


def future_box_heading(q_global: Sequence[np.ndarray], k: int, n: int, frame: LidarFrame) -> List[np.ndarray]:
    """Exact BEV heading of the ``fut_boxes`` of keyframe k in its lidar frame: the future annotation's global
    orientation rotated into keyframe k's lidar frame with full quaternions, then the angle of its +x (length) axis
    projected onto the lidar x-y plane, atan2(R[1, 0], R[0, 0]). (SparseDrive's ``fut_boxes`` yaw turns the
    pyquaternion yaw of frame k + t through the 2 x 2 block of the frame-to-frame transform instead: off by up to
    ~6e-4 rad with the tilted LIDAR_TOP.)

    Args:
        q_global: per keyframe of the scene, (M, 4) global orientations [w, x, y, z] in ``sample['anns']`` order.
        k, n: the keyframe and its number of future steps with boxes.
        frame: keyframe k's poses.

    Returns:
        n float64 (M_t,) arrays, radians, aligned with :func:`future_box_fields`' boxes (all annotations). The n
        steps are rotated in one call (row-wise arithmetic, so the values are those of one call per step).
    """
    steps = [np.asarray(q_global[k + t]).reshape(-1, 4) for t in range(1, n + 1)]
    if not steps:
        return []
    heading = lidar_heading(np.concatenate(steps), frame)
    return np.split(heading, np.cumsum([len(q) for q in steps[:-1]]))


def lidar_heading(q_global: np.ndarray, frame: LidarFrame) -> np.ndarray:
    """BEV heading (rad) in ``frame``'s lidar frame of global orientations (M, 4) [w, x, y, z]: atan2(R[1, 0],
    R[0, 0]) of the rotation moved into the lidar frame."""
    q = quat_multiply(quat_conjugate(normalize_quat(frame.calibrated_sensor["rotation"])),
                      quat_multiply(quat_conjugate(normalize_quat(frame.ego_pose["rotation"])),
                                    normalize_quat(np.asarray(q_global).reshape(-1, 4))))
    return matrix_yaw(quat_to_matrix(q)).reshape(-1)


def _base_info(nusc, sample: dict, frame: LidarFrame, location: str, check_files: bool) -> Dict[str, Any]:
    """The pose / path / identity fields of an info record, in SparseDrive's key order."""
    lidar_path = os.path.join(nusc.dataroot, frame.sample_data["filename"])
    if check_files and not os.path.isfile(lidar_path):
        raise InputError(f"keyframe lidar of sample {sample['token']}", "an existing file",
                         f"no file at {lidar_path}", "the converter needs every samples/LIDAR_TOP/*.pcd.bin")
    return {
        "lidar_path": lidar_path,
        "token": sample["token"],
        "sweeps": [],
        "cams": {},
        "scene_token": sample["scene_token"],
        "lidar2ego_translation": list(frame.calibrated_sensor["translation"]),
        "lidar2ego_rotation": list(frame.calibrated_sensor["rotation"]),
        "ego2global_translation": list(frame.ego_pose["translation"]),
        "ego2global_rotation": list(frame.ego_pose["rotation"]),
        "timestamp": sample["timestamp"],
        "map_location": location,
    }


def _agents(nusc, table: AnnotationTable, rows: np.ndarray, frame: LidarFrame, velocity_global: np.ndarray,
            fut_rows: np.ndarray, fut_valid: np.ndarray) -> Dict[str, Any]:
    """Box, name, flag and future fields of the sample's annotations ``rows`` (N,), in ``sample['anns']`` order.

    Returns {"info": fields for the info record, "gt": GT-cache fields: ``agent_fut`` (N, 12, 2) float64 absolute
    future positions in the lidar frame (steps past the last valid one repeat it, as cumsum of the stored offsets
    does), ``agent_fut_yaw`` (N, 12) float64 yaw (rad, pyquaternion convention as ``gt_boxes``) of the future
    annotations rotated into this keyframe's lidar frame (past the last valid step: the last valid yaw, the current
    one without any), ``agent_global_xy`` (N, 2) the annotations' global centres, m, and ``agent_visibility`` (N,)
    int64 visibility bins 1..4}.
    """
    n = len(rows)
    cs, pose = frame.calibrated_sensor, frame.ego_pose
    q_global = normalize_quat(table.rotation[rows].reshape(n, 4))
    q_lidar = quat_multiply(quat_conjugate(normalize_quat(cs["rotation"])),
                            quat_multiply(quat_conjugate(normalize_quat(pose["rotation"])), q_global))
    center = apply_transform(frame.global2lidar, table.translation[rows].reshape(n, 3))
    sizes = table.size[rows].reshape(n, 3)[:, [1, 0, 2]]
    boxes = np.concatenate([center, sizes, pyquaternion_yaw(q_lidar).reshape(n, 1)], axis=1)
    vel = np.zeros((n, 3))
    vel[:, :2] = velocity_global[rows, :2]
    vel = vel @ frame.global2lidar[:3, :3].T
    names = np.array([CATEGORY_TO_CLASS.get(table.category[r], table.category[r]) for r in rows])
    lidar_pts, radar_pts = table.num_lidar_pts[rows], table.num_radar_pts[rows]

    valid = fut_valid[rows]
    fut_xy = table.translation[np.maximum(fut_rows[rows], 0), :2]  # (N, 12, 2), garbage where invalid
    fut = agent_futures_lidar(fut_xy, table.translation[rows], matrix_yaw(quat_to_matrix(q_global)),
                              center, matrix_yaw(quat_to_matrix(q_lidar)))
    prev = np.concatenate([center[:, None, :2], fut[:, :-1]], axis=1)
    offsets = np.where(valid[..., None], fut - prev, 0.0)
    fut_abs = np.cumsum(offsets, axis=1) + center[:, None, :2]
    fut_yaw = _future_yaw(table.rotation[np.maximum(fut_rows[rows], 0)].reshape(n, AGENT_STEPS, 4), valid,
                          boxes[:, 6], cs["rotation"], pose["rotation"])
    info = {
        "gt_boxes": boxes,
        "gt_names": names if n else np.array([], dtype="<U1"),
        "gt_velocity": vel[:, :2].reshape(n, 2),
        "num_lidar_pts": lidar_pts,
        "num_radar_pts": radar_pts,
        "valid_flag": (lidar_pts + radar_pts) > 0,
        "instance_inds": [nusc.getind("instance", table.instance_token[r]) for r in rows],
        "gt_agent_fut_trajs": offsets.astype(np.float32).reshape(n, AGENT_STEPS, 2),
        "gt_agent_fut_masks": valid.astype(np.float32).reshape(n, AGENT_STEPS),
    }
    gt = {"agent_fut": fut_abs.reshape(n, AGENT_STEPS, 2), "agent_fut_yaw": fut_yaw,
          "agent_global_xy": table.translation[rows, :2].reshape(n, 2).copy(),
          "agent_visibility": table.visibility[rows].reshape(n).copy()}
    return {"info": info, "gt": gt}


def _future_yaw(q_fut_global: np.ndarray, valid: np.ndarray, yaw_now: np.ndarray, lidar2ego_rotation: Sequence[float],
                ego2global_rotation: Sequence[float]) -> np.ndarray:
    """Yaw of future annotations in the current lidar frame (what VAD's ``gt_agent_fut_yaw`` cumsum + current yaw
    gives, up to multiples of 2 pi).

    Args:
        q_fut_global: (N, T, 4) global orientations [w, x, y, z] of the future annotations (garbage where invalid).
        valid: (N, T) bool, leading valid steps.
        yaw_now: (N,) current lidar-frame yaw (used before the first valid step, i.e. for agents without future).
        lidar2ego_rotation / ego2global_rotation: the current keyframe's quaternions.

    Returns:
        (N, T) float64 radians; invalid steps repeat the last valid yaw.
    """
    n, t = valid.shape
    to_lidar = quat_multiply(quat_conjugate(normalize_quat(lidar2ego_rotation)),
                             quat_conjugate(normalize_quat(ego2global_rotation)))
    q = normalize_quat(q_fut_global.reshape(-1, 4))
    yaw = pyquaternion_yaw(quat_multiply(np.broadcast_to(to_lidar, q.shape), q)).reshape(n, t)
    last = np.maximum.accumulate(np.where(valid, np.arange(t)[None, :], -1), axis=1)  # last valid step <= t
    with_now = np.concatenate([np.asarray(yaw_now, dtype=np.float64).reshape(n, 1), yaw], axis=1)
    return np.take_along_axis(with_now, last + 1, axis=1)


def _visibility_bin(annotation: dict) -> int:
    """The annotation's nuScenes visibility bin 1..4 (``visibility_token`` '1' = 0-40 % ... '4' = 80-100 %)."""
    token = annotation.get("visibility_token")
    try:
        value = int(token)
    except (TypeError, ValueError):
        value = 0
    if not 1 <= value <= 4:
        raise InputError(f"sample_annotation {annotation.get('token')}", "visibility_token '1' to '4'",
                         repr(token), "check the sample_annotation table (ST-P3's obstacles need it)")
    return value
