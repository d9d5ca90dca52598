"""Frame changes, quaternions ([w, x, y, z]) and box corners: the one home of these conversions in ddeval.

Conventions: column vectors, p_dst = T_src_to_dst @ p_src; 4 x 4 homogeneous matrices; angles in radians.
"""
from __future__ import annotations

from typing import Sequence, Union

import numpy as np

ArrayLike = Union[Sequence[float], np.ndarray]


def quat_from_yaw(yaw: np.ndarray | float) -> np.ndarray:
    """Rotation about +z by `yaw` as quaternions [w, x, y, z]; shape (..., 4)."""
    half = 0.5 * np.asarray(yaw, dtype=np.float64)
    zeros = np.zeros_like(half)
    return np.stack([np.cos(half), zeros, zeros, np.sin(half)], axis=-1)


def quat_from_euler(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """Intrinsic z-y'-x'' (yaw, pitch, roll) rotation as a quaternion [w, x, y, z]."""
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    return np.array([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ])


def quat_to_matrix(q: ArrayLike) -> np.ndarray:
    """Quaternion(s) [w, x, y, z] (normalised here) to rotation matrices; shape (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def quat_multiply(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Hamilton product a * b of quaternions [w, x, y, z] (rotation b first, then a)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def yaw_of_quat(q: ArrayLike) -> np.ndarray:
    """Heading about +z of quaternions [w, x, y, z]: the ZYX Euler yaw, i.e. the angle of the rotated +x axis in the
    x-y plane (as the devkit's ``quaternion_yaw``). Equals :func:`pyquaternion_yaw` when pitch = roll = 0 only."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def transform_matrix(translation: ArrayLike, rotation: ArrayLike, inverse: bool = False) -> np.ndarray:
    """4 x 4 rigid transform from a translation (3,) and a quaternion [w, x, y, z] (or a 3 x 3 matrix)."""
    rot = np.asarray(rotation, dtype=np.float64)
    rot = quat_to_matrix(rot) if rot.shape == (4,) else rot
    t = np.asarray(translation, dtype=np.float64)
    out = np.eye(4)
    if inverse:
        out[:3, :3] = rot.T
        out[:3, 3] = -rot.T @ t
    else:
        out[:3, :3] = rot
        out[:3, 3] = t
    return out


def apply_transform(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4 x 4 transform to points (..., 3); returns (..., 3)."""
    points = np.asarray(points, dtype=np.float64)
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def box_corners_2d(center_xy: np.ndarray, length: np.ndarray, width: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Footprint corners of boxes, counter-clockwise from front-left; shapes (M, 2), (M,), (M,), (M,) -> (M, 4, 2).

    `length` is the extent along the heading `yaw` (angle of the box's forward axis from the frame's +x).
    """
    center_xy = np.asarray(center_xy, dtype=np.float64).reshape(-1, 2)
    half_l = 0.5 * np.asarray(length, dtype=np.float64).reshape(-1, 1)
    half_w = 0.5 * np.asarray(width, dtype=np.float64).reshape(-1, 1)
    signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64)  # (forward, left) multipliers
    local_f = signs[None, :, 0] * half_l  # (M, 4)
    local_l = signs[None, :, 1] * half_w
    c, s = np.cos(yaw).reshape(-1, 1), np.sin(yaw).reshape(-1, 1)
    x = center_xy[:, :1] + c * local_f - s * local_l
    y = center_xy[:, 1:] + s * local_f + c * local_l
    return np.stack([x, y], axis=-1)


# ------------------------------------------------------------------------------------------ helpers for converters


def pyquaternion_yaw(q: ArrayLike) -> np.ndarray:
    """``Quaternion(q).yaw_pitch_roll[0]`` of pyquaternion, vectorised; q (..., 4) [w, x, y, z] -> (...,) radians.

    pyquaternion's formula is atan2(2 (w z - x y), 1 - 2 (y² + z²)) on the normalised quaternion; it differs from
    :func:`yaw_of_quat` by O(pitch * roll). nuScenes converters (SparseDrive, mmdet3d) store this value as box yaw.
    """
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.arctan2(2 * (w * z - x * y), 1 - 2 * (y * y + z * z))


def quat_conjugate(q: ArrayLike) -> np.ndarray:
    """Conjugate [w, -x, -y, -z] (the inverse rotation for unit quaternions); shape (..., 4)."""
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def normalize_quat(q: ArrayLike) -> np.ndarray:
    """Unit quaternions; shape (..., 4)."""
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def matrix_yaw(rotation: np.ndarray) -> np.ndarray:
    """Heading of the rotated +x axis, atan2(R[1, 0], R[0, 0]), of rotation matrices (..., 3, 3) or transforms
    (..., 4, 4); radians. This is the devkit's ``quaternion_yaw`` (used for map patches and agent frames)."""
    rotation = np.asarray(rotation, dtype=np.float64)
    return np.arctan2(rotation[..., 1, 0], rotation[..., 0, 0])


def invert_transform(matrix: np.ndarray) -> np.ndarray:
    """Inverse of rigid 4 x 4 transforms (..., 4, 4), using R^T (no general matrix inverse)."""
    matrix = np.asarray(matrix, dtype=np.float64)
    rot_t = np.swapaxes(matrix[..., :3, :3], -1, -2)
    out = np.zeros_like(matrix)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rot_t, matrix[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def rotation_2d(angle: np.ndarray | float) -> np.ndarray:
    """2 x 2 counter-clockwise rotation matrices [[c, -s], [s, c]]; angle (...,) radians -> (..., 2, 2)."""
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([np.stack([c, -s], axis=-1), np.stack([s, c], axis=-1)], axis=-2)


def transform_boxes(boxes: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Move boxes (M, 7+) [x, y, z, l, w, h, yaw, ...] by a 4 x 4 frame change (source frame -> target frame).

    Centres: p' = R p + t (full 3-D). Yaw: the heading vector (cos yaw, sin yaw) rotated by the top-left 2 x 2 of R,
    then atan2 (as SparseDrive's dataset moves future boxes into the current lidar frame). Sizes are kept.
    Returns float64 (M, 7+); extra columns are copied.
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    out = boxes.copy()
    if len(boxes) == 0:
        return out
    out[:, :3] = apply_transform(matrix, boxes[:, :3])
    heading = np.stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6])], axis=-1) @ matrix[:2, :2].T
    out[:, 6] = np.arctan2(heading[:, 1], heading[:, 0])
    return out


def pose_matrix(translation: Sequence[float], rotation: Sequence[float]) -> np.ndarray:
    """4 x 4 transform of ONE pose, translation (3,) and quaternion [w, x, y, z] (normalised here): the same matrix
    as :func:`transform_matrix`, computed with scalar arithmetic (about 10x faster for single records)."""
    w, x, y, z = (float(v) for v in rotation)
    n = (w * w + x * x + y * y + z * z) ** 0.5
    w, x, y, z = w / n, x / n, y / n, z / n
    tx, ty, tz = (float(v) for v in translation)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w), tx],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w), ty],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y), tz],
        [0.0, 0.0, 0.0, 1.0],
    ])
