"""The 13 nuScenes tables: fixed vocabularies (category, attribute, visibility), the per-scene record container and
the writer that streams a release's tables to disk scene by scene."""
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
    """Records of one scene; lists of dicts keyed by the table name."""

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

    def encode(self) -> "EncodedScene":
        """This scene's records as JSON text, one string per record (instances finalized first)."""
        self.finalize_instances()
        return EncodedScene({name: [_record_json(r) for r in self.tables[name]] for name in STREAMED_TABLES},
                            list(self.log), list(self.commands), self.n_images)


# Tables with records of every scene (streamed); the others are small and written whole at the end.
STREAMED_TABLES = ("instance", "calibrated_sensor", "ego_pose", "scene", "sample", "sample_data", "sample_annotation")


def _record_json(record: dict) -> str:
    return json.dumps(record, indent=0)


@dataclass
class EncodedScene:
    """One scene ready to write: JSON text per record of each streamed table, its log records, the driving command
    of each keyframe and how many images were written."""

    records: Dict[str, List[str]]
    logs: List[dict]
    commands: List[str]
    n_images: int


class TableWriter:
    """Writes the 13 tables of a release into `folder`, a scene at a time, holding no scene after it is written.

    Each file is the JSON array `json.dump(records, f, indent=0)` would write for the whole table (the same bytes);
    logs shared by several scenes are written once.
    """

    def __init__(self, folder: str):
        os.makedirs(folder, exist_ok=True)
        self.folder = folder
        self.counts = {name: 0 for name in TABLE_NAMES}
        self.logs: List[dict] = []
        self._files = {name: open(os.path.join(folder, f"{name}.json"), "w") for name in STREAMED_TABLES}

    def add(self, scene: EncodedScene) -> None:
        for name, texts in scene.records.items():
            f = self._files[name]
            for text in texts:
                f.write(",\n" if self.counts[name] else "[\n")
                f.write(text)
                self.counts[name] += 1
        known = {log["token"] for log in self.logs}
        self.logs.extend(log for log in scene.logs if log["token"] not in known)

    def close(self, small: Dict[str, List[dict]]) -> None:
        """End the streamed tables and write the small ones (`small`: name -> records, plus the collected logs)."""
        for name, f in self._files.items():
            f.write("\n]" if self.counts[name] else "[]")
            f.close()
        for name, records in {**small, "log": self.logs}.items():
            with open(os.path.join(self.folder, f"{name}.json"), "w") as f:
                json.dump(records, f, indent=0)
            self.counts[name] = len(records)

    def abort(self) -> None:
        """Close the files without finishing them (the release folder is being thrown away)."""
        for f in self._files.values():
            f.close()
