"""The 13 nuScenes tables: fixed vocabularies (category, attribute, visibility) and the per-scene record container."""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from typing import Dict, List

TABLE_NAMES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
               "scene", "sample", "sample_data", "sample_annotation", "map")

# nuScenes categories with their lidarseg index (category.json of v1.0 carries `index`).
CATEGORIES = (
    ("noise", 0), ("animal", 1), ("human.pedestrian.adult", 2), ("human.pedestrian.child", 3),
    ("human.pedestrian.construction_worker", 4), ("human.pedestrian.personal_mobility", 5),
    ("human.pedestrian.police_officer", 6), ("human.pedestrian.stroller", 7), ("human.pedestrian.wheelchair", 8),
    ("movable_object.barrier", 9), ("movable_object.debris", 10), ("movable_object.pushable_pullable", 11),
    ("movable_object.trafficcone", 12), ("static_object.bicycle_rack", 13), ("vehicle.bicycle", 14),
    ("vehicle.bus.bendy", 15), ("vehicle.bus.rigid", 16), ("vehicle.car", 17), ("vehicle.construction", 18),
    ("vehicle.emergency.ambulance", 19), ("vehicle.emergency.police", 20), ("vehicle.motorcycle", 21),
    ("vehicle.trailer", 22), ("vehicle.truck", 23), ("flat.driveable_surface", 24), ("flat.other", 25),
    ("flat.sidewalk", 26), ("flat.terrain", 27), ("static.manmade", 28), ("static.other", 29),
    ("static.vegetation", 30), ("vehicle.ego", 31),
)
ATTRIBUTES = ("vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
              "pedestrian.sitting_lying_down", "pedestrian.standing", "pedestrian.moving")
VISIBILITY_LEVELS = (("1", "v0-40", 0.4), ("2", "v40-60", 0.6), ("3", "v60-80", 0.8), ("4", "v80-100", 1.01))


def vocab_token(kind: str, name: str) -> str:
    return hashlib.md5(f"{kind}:{name}".encode()).hexdigest()


def category_table() -> List[dict]:
    return [{"token": vocab_token("category", n), "name": n, "description": f"synthetic {n}", "index": i}
            for n, i in CATEGORIES]


def attribute_table() -> List[dict]:
    return [{"token": vocab_token("attribute", n), "name": n, "description": f"synthetic {n}"} for n in ATTRIBUTES]


def visibility_table() -> List[dict]:
    return [{"token": t, "level": level, "description": f"visibility of whole object is between {level[1:]}%"}
            for t, level, _ in VISIBILITY_LEVELS]


def visibility_token(fraction: float) -> str:
    """nuScenes visibility bin ('1'..'4') of the visible fraction of an object over all 6 cameras."""
    return next(t for t, _, upper in VISIBILITY_LEVELS if fraction < upper)


@dataclass
class SceneTables:
    """Records of one scene (or, after `merge`, of all scenes); lists of dicts keyed by the table name."""

    tables: Dict[str, List[dict]] = field(default_factory=lambda: {n: [] for n in TABLE_NAMES})
    commands: List[str] = field(default_factory=list)  # driving command of each keyframe (for the summary)
    n_images: int = 0

    def __getattr__(self, name: str) -> List[dict]:
        if name in TABLE_NAMES:
            return self.__dict__["tables"][name]
        raise AttributeError(name)

    def __setattr__(self, name: str, value) -> None:
        if name in TABLE_NAMES:
            self.tables[name] = value
        else:
            super().__setattr__(name, value)

    @staticmethod
    def merge(parts: List["SceneTables"]) -> "SceneTables":
        out = SceneTables()
        for part in parts:
            for name in TABLE_NAMES:
                out.tables[name].extend(part.tables[name])
            out.commands.extend(part.commands)
            out.n_images += part.n_images
        return out

    def finalize_instances(self) -> None:
        """Fill each instance's annotation count and first/last annotation from the annotations' chains."""
        by_instance: Dict[str, List[dict]] = {}
        for ann in self.sample_annotation:
            by_instance.setdefault(ann["instance_token"], []).append(ann)
        for inst in self.instance:
            anns = by_instance[inst["token"]]
            inst["nbr_annotations"] = len(anns)
            inst["first_annotation_token"] = next(a["token"] for a in anns if a["prev"] == "")
            inst["last_annotation_token"] = next(a["token"] for a in anns if a["next"] == "")

    def write(self, folder: str) -> None:
        os.makedirs(folder, exist_ok=True)
        for name in TABLE_NAMES:
            with open(os.path.join(folder, f"{name}.json"), "w") as f:
                json.dump(self.tables[name], f, indent=0)
