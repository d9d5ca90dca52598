"""Record one simulated scene as nuScenes records: keyframes, sensor files, annotations and CAN bus messages.

Timing follows nuScenes: a keyframe every 0.5 s at the LIDAR_TOP sweep time; each camera fires a few ms later as
the lidar passes its field of view (its own ego pose); optional lidar sweeps lie between keyframes and belong to the
next keyframe's sample (as in nuScenes, a non-key sample_data's `sample_token` is that of the next keyframe).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from functools import lru_cache
from typing import Dict, List, Optional, Tuple

import cv2
import numpy as np

from ddeval.data.infos import driving_commands
from ddeval.synthetic import canbus
from ddeval.synthetic.tokens import token
from ddeval.synthetic.camera import PreparedGround, box_corners, image_draws, prepare_ground, render_camera
from ddeval.synthetic.city import City
from ddeval.synthetic.lidar import cast_lidar, count_points_in_boxes, visible_fractions
from ddeval.synthetic.presets import LogSlot
from ddeval.synthetic.primitives import Cuboids
from ddeval.synthetic.rig import CAMERAS, LIDAR, Calibration, make_rig
from ddeval.synthetic.scene import ANNOTATION_RANGE, Scene
from ddeval.synthetic.tables import SceneTables, visibility_token, vocab_token
from ddeval.geometry import apply_transform, quat_from_yaw, transform_matrix

SENSOR_RANGE = 80.0  # objects within this distance of the ego are seen by the sensors
SCENE_SPACING = 60.0  # seconds between the starts of consecutive scenes of one log
JPEG_QUALITY = 92


def _log_name(location: str, index: int) -> Tuple[str, datetime]:
    """nuScenes-style log name: vehicle, capture date and local time, e.g. n008-2018-08-01-15-16-36-0400."""
    boston = location.startswith("boston")
    tz = timezone(timedelta(hours=-4 if boston else 8))
    start = datetime(2018, 8, 1, 15, 16, 36, tzinfo=tz) + timedelta(days=index, minutes=7 * index)
    vehicle = "n008" if boston else "n015"
    offset = "-0400" if boston else "+0800"
    return f"{vehicle}-{start.strftime('%Y-%m-%d-%H-%M-%S')}{offset}", start


@dataclass(frozen=True)
class RecordOptions:
    """How to record a scene: camera image size (W, H) pixels, lidar sweeps between keyframes, and whether the
    camera images are rendered and written (without them every table and sample_data record is still written)."""

    image_size: Tuple[int, int]
    sweeps: int
    images: bool = True


def record_scene(root: str, city: City, scene: Scene, log: LogSlot, options: RecordOptions,
                 ground: Optional[PreparedGround] = None) -> SceneTables:
    """Render and write every sensor file of `scene` under `root`; return its table records.

    ground: the city's ground prepared for the camera renderer (prepared here when images are rendered and it is
    None); log: the log the scene belongs to.
    """
    spec = scene.spec
    rng = np.random.default_rng([spec.seed, 7])
    out = SceneTables()
    logfile, log_start = _log_name(spec.location, log.number)
    start = log_start + timedelta(seconds=SCENE_SPACING * log.slot)
    t0_us = int(start.timestamp() * 1e6) + int(rng.integers(0, 999_999))
    log_token, scene_token = token("log", log.first_scene), token("scene", spec.name)
    out.log.append({"token": log_token, "logfile": logfile, "vehicle": logfile[:4],
                    "date_captured": log_start.strftime("%Y-%m-%d"), "location": spec.location})
    rig = make_rig(options.image_size, rng)
    calib_tokens = {c: token("calibrated_sensor", spec.name, c) for c in rig}
    for channel, cal in rig.items():
        out.calibrated_sensor.append({
            "token": calib_tokens[channel], "sensor_token": token("sensor", channel),
            "translation": list(cal.translation), "rotation": list(cal.rotation),
            "camera_intrinsic": cal.intrinsic.tolist() if cal.intrinsic is not None else []})
    if options.images and ground is None:
        ground = prepare_ground(city.layers)
    cameras = _Cameras(rig, ground if options.images else None, options.image_size)
    key_times = [0.5 * k + float(rng.normal(0, 0.002)) * (k > 0) for k in range(spec.n_keyframes)]
    sample_tokens = [token("sample", spec.name, k) for k in range(spec.n_keyframes)]
    chains: Dict[str, List[dict]] = {c: [] for c in rig}
    annotations: Dict[int, List[dict]] = {}
    for k, t in enumerate(key_times):
        us = t0_us + int(round(t * 1e6))
        out.sample.append({"token": sample_tokens[k], "timestamp": us, "scene_token": scene_token,
                           "prev": sample_tokens[k - 1] if k else "",
                           "next": sample_tokens[k + 1] if k + 1 < spec.n_keyframes else ""})
        if k > 0:
            for j in range(1, options.sweeps + 1):
                ts = key_times[k - 1] + (t - key_times[k - 1]) * j / (options.sweeps + 1)
                _lidar_record(out, chains, root, scene, rig[LIDAR], calib_tokens, logfile, t0_us, ts,
                              sample_tokens[k], False, rng)
        counts = _lidar_record(out, chains, root, scene, rig[LIDAR], calib_tokens, logfile, t0_us, t,
                               sample_tokens[k], True, rng)
        visible = _camera_records(out, chains, root, scene, cameras, calib_tokens, logfile, t0_us, t,
                                  sample_tokens[k], rng)
        _annotate(out, annotations, scene, t, sample_tokens[k], counts, visible, rng)
    _link_chains(out, chains)
    _link_annotations(out, annotations, scene)
    out.scene.append({"token": scene_token, "log_token": log_token, "nbr_samples": spec.n_keyframes,
                      "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1],
                      "name": spec.name, "description": f"synthetic drive, manoeuvres {', '.join(spec.turns)}"})
    out.commands = _commands(out, rig[LIDAR])
    out.n_images = len(CAMERAS) * spec.n_keyframes if options.images else 0
    _write_can_bus(root, scene, t0_us)
    return out


@dataclass
class _Cameras:
    """The six camera calibrations of a log, the city's prepared ground (None: images are not rendered) and the
    image size (W, H) pixels."""

    rig: Dict[str, Calibration]
    ground: Optional[PreparedGround]
    image_size: Tuple[int, int]

    def eye(self) -> np.ndarray:
        """(3,) ego-frame centre of the camera mounts: the viewpoint of the visibility panorama."""
        return np.mean([self.rig[c].translation for c in CAMERAS], axis=0)


def _camera_records(out, chains, root, scene: Scene, cameras: _Cameras, calib_tokens, logfile, t0_us: int,
                    t_key: float, sample_token: str, rng) -> Dict[int, Tuple[float, float]]:
    """The six camera sample_data records of a keyframe, each with its image when images are rendered.

    Returns {agent id: (visible amount, unoccluded amount)}: pixels summed over the six images, or, without images,
    the visible share of the agent in a panorama from the camera mounts (`visible_fractions`) over 1.
    """
    if cameras.ground is None:
        for channel in CAMERAS:
            cal = cameras.rig[channel]
            image_draws(rng)  # the draws of the image that is not rendered: the later ones stay the same
            _sample_data(out, chains, scene, cal, calib_tokens, t0_us, t_key + cal.delay, sample_token, True,
                         _camera_filename(cal, logfile, t0_us, t_key), cameras.image_size)
        return _panorama_visibility(scene, cameras, t_key)
    visible: Dict[int, Tuple[float, float]] = {}
    for channel in CAMERAS:
        for agent_id, (painted, area) in _camera_record(out, chains, root, scene, cameras, cameras.rig[channel],
                                                        calib_tokens, logfile, t0_us, t_key, sample_token,
                                                        rng).items():
            acc = visible.get(agent_id, (0.0, 0.0))
            visible[agent_id] = (acc[0] + painted, acc[1] + area)
    return visible


def _panorama_visibility(scene: Scene, cameras: _Cameras, t: float) -> Dict[int, Tuple[float, float]]:
    """{agent id: (visible share, 1.0)} of the objects in sensor range at time t, seen from the camera mounts."""
    objects = scene.objects_at(t, SENSOR_RANGE)
    eye2global = transform_matrix(*scene.ego_pose(t)) @ transform_matrix(cameras.eye(), (1.0, 0.0, 0.0, 0.0))
    return {int(i): (float(f), 1.0) for i, f in zip(objects.ids, visible_fractions(objects, eye2global))}


def _sensor_pose(scene: Scene, cal: Calibration, t: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ego translation (3,), rotation (4,) at t and the sensor -> global matrix (4, 4)."""
    translation, rotation = scene.ego_pose(t)
    ego2global = transform_matrix(translation, rotation)
    return translation, rotation, ego2global @ _mount(cal.translation, cal.rotation)


@lru_cache(maxsize=64)
def _mount(translation: Tuple[float, ...], rotation: Tuple[float, ...]) -> np.ndarray:
    """sensor -> ego (4, 4) of a calibration (computed once per sensor of a log; do not modify)."""
    return transform_matrix(translation, rotation)


def _sample_data(out: SceneTables, chains, scene: Scene, cal: Calibration, calib_tokens, t0_us: int, t: float,
                 sample_token: str, key: bool, filename: str, size: Tuple[int, int]) -> None:
    translation, rotation, _ = _sensor_pose(scene, cal, t)
    us = t0_us + int(round(t * 1e6))
    sd_token = token("sample_data", scene.spec.name, cal.channel, us)
    out.ego_pose.append({"token": sd_token, "timestamp": us, "rotation": [float(v) for v in rotation],
                         "translation": [float(v) for v in translation]})
    record = {"token": sd_token, "sample_token": sample_token, "ego_pose_token": sd_token,
              "calibrated_sensor_token": calib_tokens[cal.channel], "timestamp": us,
              "fileformat": "jpg" if cal.intrinsic is not None else "pcd", "is_key_frame": key,
              "height": size[1], "width": size[0], "filename": filename, "prev": "", "next": ""}
    out.sample_data.append(record)
    chains[cal.channel].append(record)


def _lidar_record(out, chains, root, scene, cal, calib_tokens, logfile, t0_us, t, sample_token, key, rng) -> np.ndarray:
    """Cast and write one LIDAR_TOP sweep; returns num_lidar_pts of the objects annotated at t (keyframes)."""
    us = t0_us + int(round(t * 1e6))
    folder = "samples" if key else "sweeps"
    filename = f"{folder}/{LIDAR}/{logfile}__{LIDAR}__{us}.pcd.bin"
    _, _, lidar2global = _sensor_pose(scene, cal, t)
    points, _ = cast_lidar(scene.objects_at(t, SENSOR_RANGE), lidar2global, rng)
    points = points.astype(np.float32)
    points.tofile(os.path.join(root, filename))
    _sample_data(out, chains, scene, cal, calib_tokens, t0_us, t, sample_token, key, filename, (0, 0))
    return count_points_in_boxes(points, scene.objects_at(t, ANNOTATION_RANGE), lidar2global) if key else np.zeros(0)


def _camera_filename(cal: Calibration, logfile: str, t0_us: int, t_key: float) -> str:
    us = t0_us + int(round((t_key + cal.delay) * 1e6))
    return f"samples/{cal.channel}/{logfile}__{cal.channel}__{us}.jpg"


def _camera_record(out, chains, root, scene, cameras: _Cameras, cal, calib_tokens, logfile, t0_us, t_key,
                   sample_token, rng) -> Dict[int, Tuple[float, float]]:
    """Render and write one camera image; returns {agent id: (painted pixels, unoccluded projected area)}."""
    t = t_key + cal.delay
    filename = _camera_filename(cal, logfile, t0_us, t_key)
    image_size = cameras.image_size
    _, _, cam2global = _sensor_pose(scene, cal, t)
    objects = scene.objects_at(t, SENSOR_RANGE)
    rgb, instance = render_camera(cameras.ground, objects, cal.intrinsic, cam2global, image_size[0], image_size[1],
                                  rng)
    cv2.imwrite(os.path.join(root, filename), rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    _sample_data(out, chains, scene, cal, calib_tokens, t0_us, t, sample_token, True, filename, image_size)
    painted = np.bincount(instance[instance >= 0].ravel(), minlength=len(objects))
    areas = _projected_areas(objects, cal.intrinsic, np.linalg.inv(cam2global), image_size)
    return {int(objects.ids[i]): (float(painted[i]), float(areas[i])) for i in range(len(objects)) if areas[i] > 0}


def _projected_areas(objects: Cuboids, K: np.ndarray, global2cam: np.ndarray, size: Tuple[int, int]) -> np.ndarray:
    """Area (pixels) of each box's projected convex hull, clipped to the image; 0 when a corner is behind the camera."""
    areas = np.zeros(len(objects))
    if not len(objects):
        return areas
    corners = box_corners(objects)  # (M, 8, 3) global, the renderer's own
    cam = apply_transform(global2cam, corners)
    image = np.array([[0, 0], [size[0], 0], [size[0], size[1]], [0, size[1]]], dtype=np.float32)
    for i in np.flatnonzero((cam[:, :, 2] > 0.2).all(axis=1)):
        uv = (cam[i] @ K.T)[:, :2] / cam[i, :, 2:3]
        hull = cv2.convexHull(uv.astype(np.float32))
        area, _ = cv2.intersectConvexConvex(hull, image)
        areas[i] = max(float(area), 0.0)
    return areas


def _attribute(scene: Scene, agent_id: int, speed: float) -> List[str]:
    kind = scene.agents[agent_id].kind
    category = scene.agents[agent_id].category
    if category.startswith("vehicle.bicycle") or category.startswith("vehicle.motorcycle"):
        name = "cycle.with_rider"
    elif kind == "vehicle":
        name = "vehicle.moving" if speed > 0.3 else "vehicle.stopped"
    elif kind == "pedestrian":
        name = "pedestrian.moving" if speed > 0.2 else "pedestrian.standing"
    else:
        return []
    return [vocab_token("attribute", name)]


def _radar_points(category: str, distance: float, rng: np.random.Generator) -> int:
    """A plausible radar return count: many for vehicles, few for people, decaying with distance."""
    base = 10.0 if category.startswith("vehicle") else (1.5 if category.startswith("human") else 0.6)
    return int(rng.poisson(base * np.exp(-distance / 35.0)))


def _annotate(out, annotations, scene: Scene, t: float, sample_token: str, counts: np.ndarray,
              visible: Dict[int, List[float]], rng) -> None:
    objects = scene.objects_at(t, ANNOTATION_RANGE)
    ego_xy = scene.traj.at(t)[0][0]
    speeds = scene.speeds_at(t, objects.ids)
    for i, agent_id in enumerate(objects.ids.tolist()):
        distance = float(np.linalg.norm(objects.center[i, :2] - ego_xy))
        radar = _radar_points(objects.category[i], distance, rng)
        if counts[i] + radar == 0 and distance > 30.0:
            continue  # nothing sees it: not annotated, as a far occluded object in nuScenes
        painted, area = visible.get(agent_id, (0.0, 0.0))
        fraction = painted / area if area > 0 else 0.0
        annotations.setdefault(agent_id, []).append({
            "token": token("sample_annotation", sample_token, agent_id), "sample_token": sample_token,
            "instance_token": token("instance", scene.spec.name, agent_id),
            "visibility_token": visibility_token(min(fraction, 1.0)),
            "attribute_tokens": _attribute(scene, agent_id, float(speeds[i])),
            "translation": [float(v) for v in objects.center[i]], "size": [float(v) for v in objects.wlh[i]],
            "rotation": [float(v) for v in quat_from_yaw(objects.yaw[i])], "prev": "", "next": "",
            "num_lidar_pts": int(counts[i]), "num_radar_pts": radar})


def _link_chains(out: SceneTables, chains: Dict[str, List[dict]]) -> None:
    for records in chains.values():
        records.sort(key=lambda r: r["timestamp"])
        for a, b in zip(records[:-1], records[1:]):
            a["next"], b["prev"] = b["token"], a["token"]


def _link_annotations(out: SceneTables, annotations: Dict[int, List[dict]], scene: Scene) -> None:
    """Chain each instance's annotations over the keyframes it was annotated in; add the instance records."""
    for agent_id, anns in annotations.items():
        for a, b in zip(anns[:-1], anns[1:]):
            a["next"], b["prev"] = b["token"], a["token"]
        out.sample_annotation.extend(anns)
        out.instance.append({"token": anns[0]["instance_token"], "category_token": vocab_token(
            "category", scene.agents[agent_id].category), "nbr_annotations": len(anns),
            "first_annotation_token": anns[0]["token"], "last_annotation_token": anns[-1]["token"]})


def _commands(out: SceneTables, lidar: Calibration) -> List[str]:
    """Driving command of every keyframe, from the written LIDAR_TOP keyframe poses (the nuScenes rule)."""
    poses = {r["token"]: r for r in out.ego_pose}
    key_lidar = sorted((r for r in out.sample_data if r["is_key_frame"] and r["fileformat"] == "pcd"),
                       key=lambda r: r["timestamp"])
    lidar2ego = transform_matrix(lidar.translation, lidar.rotation)
    return driving_commands([transform_matrix(poses[r["ego_pose_token"]]["translation"],
                                              poses[r["ego_pose_token"]]["rotation"]) @ lidar2ego
                             for r in key_lidar])


def _write_can_bus(root: str, scene: Scene, t0_us: int) -> None:
    ego = scene.agents[0]
    route = ego.route.points[::10]
    for name, messages in canbus.can_messages(scene, t0_us, route).items():
        with open(os.path.join(root, "can_bus", f"{scene.spec.name}_{name}.json"), "w") as f:
            f.write(json.dumps(messages))  # dumps: the C encoder (dump streams in Python)
