"""The nuScenes vocabularies and fixed sizes that every part of ddeval shares: the one home of each of them.

Orders matter: label ``k`` of a detection / map head is ``DETECTION_CLASSES[k]`` / ``MAP_CLASSES[k]``, the one-hot
``gt_ego_fut_cmd`` is indexed by ``COMMANDS``, and ``info['cams']`` follows ``CAMERAS``.
"""
from __future__ import annotations

from typing import Dict, Tuple

#: Camera order of ``info['cams']`` and of every image batch (the camera index used everywhere downstream).
CAMERAS: Tuple[str, ...] = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT",
                            "CAM_BACK_RIGHT")

#: nuScenes detection classes in SparseDrive / VAD config order (labels 0..9).
DETECTION_CLASSES: Tuple[str, ...] = (
    "car", "truck", "construction_vehicle", "bus", "trailer",
    "barrier", "motorcycle", "bicycle", "pedestrian", "traffic_cone",
)
#: The detection classes that the planning protocols count as vehicles / humans.
VEHICLE_CLASSES: Tuple[str, ...] = (
    "car", "truck", "construction_vehicle", "bus", "trailer", "motorcycle", "bicycle",
)
HUMAN_CLASSES: Tuple[str, ...] = ("pedestrian",)

#: nuScenes category -> detection class, the NameMapping of the devkit / mmdet3d that every reference converter
#: applies (SparseDrive, VAD, UniAD; BEV-Planner's own table maps the same 14 categories and 'ignore's the rest).
#: Categories not listed (emergency vehicles, wheelchairs, strollers, personal mobility, animals, debris, ...) keep
#: their raw name and are in no detection class.
CATEGORY_TO_CLASS: Dict[str, str] = {
    "movable_object.barrier": "barrier", "vehicle.bicycle": "bicycle", "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus", "vehicle.car": "car", "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle", "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian", "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian", "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer", "vehicle.truck": "truck",
}

#: SparseDrive's ``NuScenes3DDataset.DefaultAttribute``: the attribute written for a detection class when no
#: velocity rule applies.
DEFAULT_ATTRIBUTE: Dict[str, str] = {
    "car": "vehicle.parked", "pedestrian": "pedestrian.moving", "trailer": "vehicle.parked",
    "truck": "vehicle.parked", "bus": "vehicle.moving", "motorcycle": "cycle.without_rider",
    "construction_vehicle": "vehicle.parked", "bicycle": "cycle.without_rider", "barrier": "",
    "traffic_cone": "",
}

#: Online-map classes in SparseDrive's label order (labels 0..2, the integer keys of ``map_annos``).
MAP_CLASSES: Tuple[str, ...] = ("ped_crossing", "divider", "boundary")

#: Driving commands in the order of the one-hot ``gt_ego_fut_cmd``.
COMMANDS: Tuple[str, ...] = ("right", "left", "straight")
#: Command threshold on the lateral (lidar x, right-positive) position of the ego at the last future step (m).
COMMAND_THRESHOLD_M = 2.0

#: Ego future: 6 waypoints; agent future: 12 waypoints; both 0.5 s apart.
EGO_STEPS = 6
AGENT_STEPS = 12
DT_S = 0.5


def command_index(lateral_x: float, threshold: float = COMMAND_THRESHOLD_M) -> int:
    """0 right if x >= threshold, 1 left if x <= -threshold, else 2 straight (x: lidar lateral, right-positive, m)."""
    return 0 if lateral_x >= threshold else 1 if lateral_x <= -threshold else 2
