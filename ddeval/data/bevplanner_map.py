"""BEV-Planner's road-boundary ground truth of one sample (the polylines its ``gt_fut_segmentations_plus`` raster is
drawn from), computed by ddeval's own map code.

What BEV-Planner (NVlabs/BEV-Planner ``01c28d6``; test pipeline of ``configs/bev_next/bev_planner*.py``) does, and
this module reproduces:

* **Frame.** The current **ego** frame (rear axle, x forward, y left, metres): the map patch is centred on the ego
  pose of the LIDAR_TOP keyframe and turned by its heading. The pose is the float32 ``ego_pose`` matrix of its
  dataset (``torch.FloatTensor``), so the centre is the float32-rounded translation and the heading is
  ``atan2(R[1, 0], R[0, 0])`` of the float32 rotation matrix, in degrees.
* **ROI.** 102.4 m along x (forward) by 50 m along y (lateral): the patch size is ``(min(102.4, 50), 102.4)`` =
  (height, width) of the devkit's patch box.
* **Boundary.** The contour of the union of the ``road_segment`` and ``lane`` polygons clipped to the patch; exteriors
  clockwise, holes counter-clockwise, each clipped to the ROI shrunk by 0.2 m (|x| <= 51.0, |y| <= 24.8) and
  line-merged: the same rule as SparseDrive's ``map_annos`` boundary, on another patch in another frame
  (:meth:`ddeval.data.map_vectors.LocationMap.boundary_lines`).
* **Points.** Every boundary line is resampled to **20 points** evenly spaced along its length (both ends included,
  ``line.interpolate``), rounded to float32 and clamped to |x| <= 51.2, |y| <= 25 (a no-op after the clip).
* **Empty map.** When the patch holds no divider, no ped crossing and no boundary at all, BEV-Planner substitutes the
  map of a fixed pose (boston-seaport, (1178.1282, 1140.1135), 143.6049566307475 degrees; its ``has_valid_map``
  flag becomes False but the raster is still drawn from it). :data:`FALLBACK_POSE`.

The raster itself (cells = ``(p - bx) / dx`` in float32, clipped to [0, 999], truncated, ``cv2.line`` of width 1) is
:func:`ddeval.metrics.planning.rasterise_boundaries` with ``boundaries_frame="ego"``.
"""
from __future__ import annotations

from typing import Callable, List, Sequence, Tuple

import numpy as np
import shapely
from shapely.geometry import LineString

from ddeval.data.map_vectors import LocationMap

#: ROI (x extent = forward, y extent = lateral) in metres, ego frame.
ROI_SIZE: Tuple[float, float] = (102.4, 50.0)
#: Points per boundary line (``map_fixed_ptsnum_per_line``).
POINTS_PER_LINE = 20
#: (location, x, y, heading in degrees) that BEV-Planner uses when a sample's patch has no map element at all.
FALLBACK_POSE: Tuple[str, float, float, float] = ("boston-seaport", 1178.1282, 1140.1135, 143.6049566307475)


def map_pose(ego2global_translation: Sequence[float], ego2global_rotation: Sequence[float]
             ) -> Tuple[float, float, float]:
    """Patch centre (x, y) in metres and heading in degrees of BEV-Planner's map patch, from the keyframe's
    ``ego2global`` pose (translation (3,), quaternion [w, x, y, z]), along its float32 route."""
    from pyquaternion import Quaternion

    rot32 = Quaternion(ego2global_rotation).rotation_matrix.astype(np.float32)
    yaw = np.arctan2(float(rot32[1, 0]), float(rot32[0, 0]))
    t32 = np.asarray(ego2global_translation, dtype=np.float64).astype(np.float32)
    return float(t32[0]), float(t32[1]), float(yaw / np.pi * 180)


def resample_line(line: LineString, num: int = POINTS_PER_LINE, roi_size: Tuple[float, float] = ROI_SIZE
                  ) -> np.ndarray:
    """``num`` points evenly spaced along ``line`` (ends included) as float32 (num, 2), clamped to the ROI."""
    distances = np.linspace(0, line.length, num)
    points = shapely.get_coordinates(shapely.line_interpolate_point(line, distances)).astype(np.float32)
    half = np.array([roi_size[0] / 2, roi_size[1] / 2], dtype=np.float32)
    return np.clip(points, -half, half)


def boundaries_at(location_map: LocationMap, x: float, y: float, yaw_deg: float) -> List[LineString]:
    """Raw boundary lines of the BEV-Planner patch at (x, y, yaw_deg), ego frame (``location_map`` has any ROI)."""
    lm = location_map.with_roi(ROI_SIZE)
    return lm.boundary_lines(lm.patch(x, y, yaw_deg), x, y, yaw_deg)


def sample_boundaries(map_for: Callable[[str], LocationMap], location: str,
                      ego2global_translation: Sequence[float], ego2global_rotation: Sequence[float]
                      ) -> Tuple[List[np.ndarray], bool]:
    """BEV-Planner's boundary polylines of one keyframe: float32 (20, 2) arrays in the ego frame (metres), and whether
    the empty-map fallback (:data:`FALLBACK_POSE`) supplied them.

    Args:
        map_for: location -> :class:`LocationMap` (any ROI; only its layers are used).
        location: the sample's map location.
        ego2global_translation / ego2global_rotation: the LIDAR_TOP keyframe's ego pose (quaternion [w, x, y, z]).
    """
    x, y, yaw_deg = map_pose(ego2global_translation, ego2global_rotation)
    lm = map_for(location).with_roi(ROI_SIZE)
    patch = lm.patch(x, y, yaw_deg)
    lines = lm.boundary_lines(patch, x, y, yaw_deg)
    fallback = not lines and not lm.has_dividers_or_crossings(patch, x, y, yaw_deg)
    if fallback:
        loc, fx, fy, fdeg = FALLBACK_POSE
        lines = boundaries_at(map_for(loc), fx, fy, fdeg)
    return [resample_line(line) for line in lines], fallback
