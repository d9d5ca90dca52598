"""Lidar-frame detection boxes -> nuScenes submission boxes (global frame), as SparseDrive writes its detections.

SparseDrive's ``output_to_nusc_box`` + ``lidar_nusc_box_to_global`` and its attribute rule, in numpy. No devkit
import: `ddeval test` of a detection model converts every box with it, and :mod:`ddeval.metrics.detection`
(which scores them through the devkit) re-exports it.
"""
from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np

from ddeval.geometry import quat_from_yaw, quat_multiply, quat_to_matrix
from ddeval.vocab import DEFAULT_ATTRIBUTE

_MOVING_VEHICLES = ("car", "construction_vehicle", "bus", "truck", "trailer")


def _attributes(names: np.ndarray, speed: np.ndarray) -> List[str]:
    """SparseDrive's attribute rule: moving above 0.2 m/s, per-class defaults otherwise."""
    out = []
    for name, moving in zip(names, speed > 0.2):
        if moving and name in _MOVING_VEHICLES:
            out.append("vehicle.moving")
        elif moving and name in ("bicycle", "motorcycle"):
            out.append("cycle.with_rider")
        elif not moving and name == "pedestrian":
            out.append("pedestrian.standing")
        elif not moving and name == "bus":
            out.append("vehicle.stopped")
        else:
            out.append(DEFAULT_ATTRIBUTE[name])
    return out


def in_class_range(boxes: np.ndarray, names: Sequence[str], lidar2ego_translation: Sequence[float],
                   lidar2ego_rotation: Sequence[float], class_range: Optional[Mapping[str, float]]) -> np.ndarray:
    """(N,) bool: box ``i``'s centre, (N, >=3) lidar frame, lies within ``class_range[names[i]]`` metres of the ego
    in its x-y plane (all True when ``class_range`` is None)."""
    b = np.asarray(boxes, dtype=np.float64)
    centre_ego = b[:, :3] @ quat_to_matrix(lidar2ego_rotation).T + np.asarray(lidar2ego_translation, dtype=np.float64)
    return _within_class_range(centre_ego, names, class_range)


def _within_class_range(centre_ego: np.ndarray, names: Sequence[str],
                        class_range: Optional[Mapping[str, float]]) -> np.ndarray:
    """(N,) bool from (N, >=2) ego-frame centres: planar distance <= the name's range (all True without ranges)."""
    if class_range is None:
        return np.ones(len(centre_ego), dtype=bool)
    return np.linalg.norm(centre_ego[:, :2], axis=1) <= np.array([class_range[n] for n in names], dtype=np.float64)


def lidar_boxes_to_submission(boxes: np.ndarray, scores: np.ndarray, names: Sequence[str],
                              lidar2ego_translation: Sequence[float], lidar2ego_rotation: Sequence[float],
                              ego2global_translation: Sequence[float], ego2global_rotation: Sequence[float],
                              class_range: Optional[Mapping[str, float]] = None) -> List[Dict[str, Any]]:
    """Lidar-frame boxes -> nuScenes submission boxes (global frame), as SparseDrive formats its detections.

    Args:
        boxes: (N, 9) ``[x, y, z, l, w, h, yaw, vx, vy]``, current LIDAR_TOP frame, geometric centre, l along yaw,
            velocity in m/s in the lidar frame.
        scores: (N,) detection scores.
        names: N detection names.
        lidar2ego_* / ego2global_*: the sample's calibrated-sensor and ego poses (translation, quaternion w x y z).
        class_range: drop boxes whose ego-frame planar distance exceeds ``class_range[name]`` (SparseDrive passes
            the detection config's ranges); None keeps every box.

    Returns:
        List of submission dicts (no ``sample_token``), attributes by SparseDrive's rule.
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 9)
    names = np.asarray(list(names), dtype=object)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    q_box = quat_from_yaw(b[:, 6])
    vel = np.concatenate([b[:, 7:9], np.zeros((len(b), 1))], axis=1)
    r1, t1 = quat_to_matrix(lidar2ego_rotation), np.asarray(lidar2ego_translation, dtype=np.float64)
    r2, t2 = quat_to_matrix(ego2global_rotation), np.asarray(ego2global_translation, dtype=np.float64)
    centre_ego = b[:, :3] @ r1.T + t1
    keep = _within_class_range(centre_ego, names, class_range)
    centre = centre_ego @ r2.T + t2
    quat = quat_multiply(np.asarray(ego2global_rotation, dtype=np.float64),
                         quat_multiply(np.asarray(lidar2ego_rotation, dtype=np.float64), q_box))
    vel_g = vel @ (r2 @ r1).T
    attrs = _attributes(names, np.linalg.norm(vel_g[:, :2], axis=1))
    return [{"translation": centre[i].tolist(), "size": b[i, [4, 3, 5]].tolist(), "rotation": quat[i].tolist(),
             "velocity": vel_g[i, :2].tolist(), "detection_name": str(names[i]),
             "detection_score": float(scores[i]), "attribute_name": attrs[i]}
            for i in np.nonzero(keep)[0]]
