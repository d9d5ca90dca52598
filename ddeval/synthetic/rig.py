"""The sensor rig of the synthetic car: 6 cameras and LIDAR_TOP, mounted (and timed) as on the nuScenes Renault Zoe."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Tuple

import numpy as np

from ddeval.geometry import quat_multiply
from ddeval.vocab import CAMERAS

LIDAR = "LIDAR_TOP"
NATIVE_SIZE = (1600, 900)

# channel: (translation in the ego frame (x forward, y left, z up), viewing yaw in the ego frame (deg), focal (px),
#           capture delay after the lidar keyframe (s): the lidar spins and triggers each camera as it passes)
_CAMERA_MOUNTS = {
    "CAM_FRONT": ((1.70, 0.016, 1.51), 0.0, 1266.4, 0.000),
    "CAM_FRONT_RIGHT": ((1.55, -0.49, 1.50), -55.0, 1260.5, 0.008),
    "CAM_BACK_RIGHT": ((1.04, -0.48, 1.56), -110.0, 1259.5, 0.017),
    "CAM_BACK": ((0.03, 0.0, 1.57), 180.0, 809.2, 0.025),
    "CAM_BACK_LEFT": ((1.04, 0.48, 1.56), 110.0, 1256.7, 0.033),
    "CAM_FRONT_LEFT": ((1.52, 0.49, 1.51), 55.0, 1272.6, 0.042),
}
# LIDAR_TOP as in nuScenes: x right, y forward, z up, i.e. rotated about -90 deg about z (plus a tiny tilt).
LIDAR_TRANSLATION = (0.943713, 0.0, 1.84023)
LIDAR_ROTATION = (0.7077955119163518, -0.006492242056004365, 0.010646214713995808, -0.7063073142877817)


@dataclass(frozen=True)
class Calibration:
    """One sensor's mounting: sensor -> ego translation (3,), rotation [w, x, y, z], intrinsic (3, 3) or None."""

    channel: str
    translation: Tuple[float, float, float]
    rotation: Tuple[float, float, float, float]
    intrinsic: np.ndarray | None
    delay: float  # seconds after the lidar keyframe at which the sensor captures


def camera_rotation(view_yaw: float, pitch: float = 0.0) -> np.ndarray:
    """Quaternion [w, x, y, z] of a camera (x right, y down, z forward) looking along `view_yaw` in the ego frame."""
    c, s = np.cos(view_yaw), np.sin(view_yaw)
    forward = np.array([c * np.cos(pitch), s * np.cos(pitch), -np.sin(pitch)])
    right = np.array([s, -c, 0.0])
    down = np.cross(forward, right)
    return _matrix_to_quat(np.stack([right, down, forward], axis=1))


def _matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) to a unit quaternion [w, x, y, z] with w >= 0."""
    w = np.sqrt(max(0.0, 1.0 + m[0, 0] + m[1, 1] + m[2, 2])) / 2
    x = np.sqrt(max(0.0, 1.0 + m[0, 0] - m[1, 1] - m[2, 2])) / 2
    y = np.sqrt(max(0.0, 1.0 - m[0, 0] + m[1, 1] - m[2, 2])) / 2
    z = np.sqrt(max(0.0, 1.0 - m[0, 0] - m[1, 1] + m[2, 2])) / 2
    x = np.copysign(x, m[2, 1] - m[1, 2])
    y = np.copysign(y, m[0, 2] - m[2, 0])
    z = np.copysign(z, m[1, 0] - m[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def make_rig(image_size: Tuple[int, int], rng: np.random.Generator) -> Dict[str, Calibration]:
    """Calibrations for one log: nuScenes-like mounts with millimetre/milliradian jitter, intrinsics scaled to W x H."""
    width, height = image_size
    sx, sy = width / NATIVE_SIZE[0], height / NATIVE_SIZE[1]
    rig = {}
    for channel in CAMERAS:
        (tx, ty, tz), yaw_deg, focal, delay = _CAMERA_MOUNTS[channel]
        yaw = np.deg2rad(yaw_deg) + rng.normal(0, 0.003)
        rotation = camera_rotation(yaw, pitch=rng.normal(0, 0.004))
        cx, cy = 800.0 + rng.normal(0, 10), 480.0 + rng.normal(0, 10)
        intrinsic = np.array([[focal * sx, 0.0, cx * sx], [0.0, focal * sy, cy * sy], [0.0, 0.0, 1.0]])
        translation = tuple(float(v) for v in np.array([tx, ty, tz]) + rng.normal(0, 0.005, 3))
        rig[channel] = Calibration(channel, translation, tuple(float(v) for v in rotation), intrinsic, delay)
    jitter = np.array([1.0, *rng.normal(0, 0.0005, 3)])
    lidar_q = quat_multiply(np.array(LIDAR_ROTATION), jitter / np.linalg.norm(jitter))
    rig[LIDAR] = Calibration(LIDAR, LIDAR_TRANSLATION, tuple(float(v) for v in lidar_q), None, 0.0)
    return rig


def channels() -> List[str]:
    return [*CAMERAS, LIDAR]
