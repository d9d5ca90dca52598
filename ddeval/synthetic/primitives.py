"""Plain data shared by the synthetic world, its sensors and the writer (global frame, metres, radians)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List

import numpy as np


@dataclass
class MapLayers:
    """2-D geometry of one city in the global (map) frame, metres; ground plane z = 0.

    Polygons are (n, 2) float arrays, counter-clockwise, first vertex not repeated.
    Polylines are (n, 2) float arrays.
    """

    drivable: List[np.ndarray] = field(default_factory=list)  # road surface, intersections included
    walkways: List[np.ndarray] = field(default_factory=list)  # sidewalks
    blocks: List[np.ndarray] = field(default_factory=list)  # city-block interiors behind the sidewalks (scenery)
    ped_crossings: List[np.ndarray] = field(default_factory=list)  # zebra-crossing rectangles
    stop_lines: List[np.ndarray] = field(default_factory=list)  # thin rectangles across the lanes
    lane_dividers: List[np.ndarray] = field(default_factory=list)  # dashed white lines between same-direction lanes
    road_dividers: List[np.ndarray] = field(default_factory=list)  # solid (yellow) lines between opposite directions
    road_boundaries: List[np.ndarray] = field(default_factory=list)  # curbs: the edge of the drivable surface


@dataclass
class Cuboids:
    """The annotated objects at one instant, global frame.

    center: (M, 3) geometric box centre [x, y, z]; wlh: (M, 3) nuScenes size [width, length, height];
    yaw: (M,) heading about +z (0 = along global +x); category: M nuScenes category names
    (e.g. 'vehicle.car'); ids: (M,) int, stable per object (instance index).
    """

    center: np.ndarray
    wlh: np.ndarray
    yaw: np.ndarray
    category: List[str]
    ids: np.ndarray

    def __len__(self) -> int:
        return int(self.center.shape[0])

    @staticmethod
    def empty() -> "Cuboids":
        return Cuboids(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), [], np.zeros(0, dtype=np.int64))
