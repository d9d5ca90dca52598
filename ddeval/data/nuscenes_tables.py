"""What ``create-data`` and ``ddeval test`` need from the nuScenes devkit, without importing its heavy modules.

``import nuscenes`` (any submodule) runs ``nuscenes/__init__.py``, which imports the whole ``NuScenes`` class module
and with it matplotlib, scikit-learn, SciPy, pandas, OpenCV and PIL: 1.5-3 s on the shared CPUs, a third of a mini
conversion. The converter only needs the tables, three lookups and two constants, and `ddeval test` two more
constants, so this module provides them:

* :class:`NuScenesTables`: the 13 tables with the devkit's reverse index (``get``, ``getind``, ``sample['data']``,
  ``sample['anns']``, ``sample_annotation['category_name']``, ``sample_data['channel']`` / ``['sensor_modality']``,
  ``log['map_token']``), built the way ``NuScenes.__make_reverse_index__`` builds them (same records, same order,
  same "last keyframe of a channel wins" rule), so every derived field is the devkit's.
* :class:`CanBusReader`: ``NuScenesCanBus.get_messages`` (file name, scene-name check, no-CAN blacklist, lower-cased
  keys of dict messages).
* :func:`split_scene_names`: the scene lists of ``nuscenes.utils.splits``.
* :func:`detection_class_range` and :func:`detection_vocabulary`: the class ranges of a devkit detection config
  (``config_factory``) and the detection and attribute names (``nuscenes.eval.detection.constants``); `ddeval test`
  of a detection model filters its boxes by those ranges and checks those names as it writes them, and importing
  the devkit for them cost that command 3-5 s.

The constants (the split lists, the CAN blacklist, the class ranges and the names) are read from the *installed*
devkit's files (the top-level assignments of its source, nothing else of those modules runs; the config's JSON); if
a file ever stops having that shape, the real devkit modules are imported instead, so the answer is always the
devkit's.

Not reproduced: the devkit's lidarseg / panoptic / image_annotations tables and map masks (the converter reads none
of them; the map PNGs are checked by :mod:`ddeval.data.preflight`).
"""
from __future__ import annotations

import ast
import errno
import gc
import importlib.util
import json
import os
import re
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path
from typing import Any, Dict, List, Sequence, Tuple, Union

#: The tables, in the devkit's load order.
TABLE_NAMES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
               "scene", "sample", "sample_data", "sample_annotation", "map")
_SCENE_NAME = re.compile(r"^scene-\d\d\d\d$")
#: CAN message types the devkit accepts (``NuScenesCanBus.all_messages``).
CAN_MESSAGES = ("ms_imu", "pose", "steeranglefeedback", "vehicle_monitor", "zoesensors", "zoe_veh_info", "meta",
                "route")


class NuScenesTables:
    """The nuScenes tables of ``<dataroot>/<version>/`` with the devkit's reverse index; a drop-in for the parts of
    ``nuscenes.nuscenes.NuScenes`` the converter uses (``version``, ``dataroot``, one attribute per table, ``get``,
    ``getind``).

    Raises what the devkit raises on bad tables (``ValueError`` for unparsable JSON, ``KeyError`` for a missing field
    or a dangling token, ``TypeError`` for a record that is not an object, ``IndexError`` for an empty map table).
    """

    table_names = TABLE_NAMES

    def __init__(self, version: str, dataroot: str):
        self.version = version
        self.dataroot = dataroot
        if not os.path.isdir(self.table_root):
            raise FileNotFoundError(errno.ENOENT, f"no {version}/ tables folder in the dataroot", self.table_root)
        with gc_paused():  # millions of acyclic records: collections during the load only rescan them
            for name in TABLE_NAMES:
                setattr(self, name, self._load_table(name))
            self._make_reverse_index()

    @property
    def table_root(self) -> str:
        """The folder of the version's tables."""
        return os.path.join(self.dataroot, self.version)

    def _load_table(self, name: str) -> List[dict]:
        with open(os.path.join(self.table_root, f"{name}.json")) as f:
            return json.load(f)

    def _make_reverse_index(self) -> None:
        """Token -> row per table and the devkit's shortcut fields (see the module docstring)."""
        self._token2ind: Dict[str, Dict[str, int]] = {
            name: {rec["token"]: i for i, rec in enumerate(getattr(self, name))} for name in TABLE_NAMES}
        category_name: Dict[str, str] = {}  # instance token -> name, resolved on first use as the devkit does
        for rec in self.sample_annotation:
            inst = rec["instance_token"]
            if inst not in category_name:
                category_name[inst] = self.get("category", self.get("instance", inst)["category_token"])["name"]
            rec["category_name"] = category_name[inst]
        sensor_of: Dict[str, dict] = {}  # calibrated_sensor token -> sensor record
        for rec in self.sample_data:
            cs = rec["calibrated_sensor_token"]
            if cs not in sensor_of:
                sensor_of[cs] = self.get("sensor", self.get("calibrated_sensor", cs)["sensor_token"])
            sensor = sensor_of[cs]
            rec["sensor_modality"] = sensor["modality"]
            rec["channel"] = sensor["channel"]
        for rec in self.sample:
            rec["data"] = {}
            rec["anns"] = []
        for rec in self.sample_data:
            if rec["is_key_frame"]:
                self.get("sample", rec["sample_token"])["data"][rec["channel"]] = rec["token"]
        for rec in self.sample_annotation:
            self.get("sample", rec["sample_token"])["anns"].append(rec["token"])
        if "log_tokens" not in self.map[0]:
            raise KeyError("log_tokens not in the map table (the teaser dataset's layout)")
        log_to_map = {log_token: rec["token"] for rec in self.map for log_token in rec["log_tokens"]}
        for rec in self.log:
            rec["map_token"] = log_to_map[rec["token"]]

    def get(self, table_name: str, token: str) -> dict:
        """The record of ``token`` in ``table_name`` (``KeyError`` if absent)."""
        return getattr(self, table_name)[self._token2ind[table_name][token]]

    def getind(self, table_name: str, token: str) -> int:
        """The row of ``token`` in ``table_name``."""
        return self._token2ind[table_name][token]


@contextmanager
def gc_paused():
    """Disable Python's cyclic garbage collector inside the block (restored afterwards). Loading trainval's tables
    creates millions of dicts and lists without cycles; every full collection would walk all of them again."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


class CanBusReader:
    """``NuScenesCanBus.get_messages`` of ``<dataroot>/can_bus/`` (same checks, same results, same exceptions)."""

    def __init__(self, dataroot: str):
        self.can_dir = os.path.join(dataroot, "can_bus")
        if not os.path.isdir(self.can_dir):
            raise FileNotFoundError(errno.ENOENT, "no can_bus/ folder (the CAN bus expansion) in the dataroot",
                                    self.can_dir)
        self.can_blacklist = can_blacklist()

    def get_messages(self, scene_name: str, message_name: str, print_warnings: bool = True
                     ) -> Union[List[Dict[str, Any]], Dict[str, Any]]:
        """The messages of one type of one scene (a list; a dict for ``meta``, keys lower-cased). Raises for a
        scene the devkit lists as having no CAN data, a bad name or a missing file. ``print_warnings`` is accepted
        for the devkit's signature; the devkit's warnings concern ``route`` / ``vehicle_monitor`` only."""
        if not _SCENE_NAME.match(scene_name):
            raise ValueError(f"CAN bus: {scene_name!r} is not a scene name of the form scene-NNNN")
        if message_name not in CAN_MESSAGES:
            raise ValueError(f"CAN bus: {message_name!r} is not one of the message types {list(CAN_MESSAGES)}")
        if int(scene_name[-4:]) in self.can_blacklist:
            raise ValueError(f"CAN bus: {scene_name} is on the devkit's list of scenes recorded without CAN data")
        with open(os.path.join(self.can_dir, f"{scene_name}_{message_name}.json")) as f:
            messages = json.load(f)
        if not isinstance(messages, (list, dict)):
            raise ValueError(f"CAN bus file of {scene_name} / {message_name}: a JSON list or object expected, "
                             f"found {type(messages).__name__}")
        if isinstance(messages, dict):
            messages = {k.lower(): v for k, v in messages.items()}
        return messages


# ------------------------------------------------------------------------------------ constants of the devkit
def _devkit_file(*parts: str) -> Path:
    """A source file of the installed devkit, found without importing it."""
    spec = importlib.util.find_spec("nuscenes")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("the nuScenes devkit (nuscenes-devkit) is not installed")
    return Path(list(spec.submodule_search_locations)[0]).joinpath(*parts)


def _top_level_values(path: Path, names: Sequence[str]) -> Dict[str, Any]:
    """Evaluate only the top-level ``name = <expression>`` statements of a Python file (no imports, no
    functions; builtins only) and return the requested names."""
    tree = ast.parse(path.read_text(), str(path))
    body = [node for node in tree.body if isinstance(node, ast.Assign)
            and all(isinstance(t, ast.Name) for t in node.targets)]
    namespace: Dict[str, Any] = {"__builtins__": {"list": list, "sorted": sorted, "set": set}}
    exec(compile(ast.Module(body=body, type_ignores=[]), str(path), "exec"), namespace)
    return {name: namespace[name] for name in names}


@lru_cache(maxsize=None)
def split_scene_names(split: str) -> tuple:
    """The scene names of a split of ``nuscenes.utils.splits`` (``train``, ``val``, ``mini_train``, ...)."""
    try:
        values = _top_level_values(_devkit_file("utils", "splits.py"), [split])[split]
        if isinstance(values, list) and all(isinstance(v, str) for v in values):
            return tuple(values)
    except (OSError, SyntaxError, KeyError, NameError, TypeError, ValueError):
        pass
    from nuscenes.utils import splits  # the source changed shape: ask the devkit itself

    return tuple(getattr(splits, split))


@lru_cache(maxsize=None)
def can_blacklist() -> frozenset:
    """Scene numbers the devkit's ``NuScenesCanBus`` reports as having no CAN bus data."""
    try:
        tree = ast.parse(_devkit_file("can_bus", "can_bus_api.py").read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Assign) and any(isinstance(t, ast.Attribute) and t.attr == "can_blacklist"
                                                    for t in node.targets):
                return frozenset(int(v) for v in ast.literal_eval(node.value))
    except (OSError, SyntaxError, ValueError, TypeError):
        pass
    import tempfile

    from nuscenes.can_bus.can_bus_api import NuScenesCanBus

    with tempfile.TemporaryDirectory() as tmp:  # its constructor only needs a can_bus/ folder
        os.mkdir(os.path.join(tmp, "can_bus"))
        return frozenset(NuScenesCanBus(dataroot=tmp).can_blacklist)


def detection_class_range(config: str = "detection_cvpr_2019") -> Dict[str, float]:
    """{detection class: range (m)} of the devkit's detection config ``config`` (``config_factory(config)
    .class_range``), read from its JSON file: beyond it the devkit drops a box, measured in the ego's x-y plane."""
    try:
        with open(_devkit_file("eval", "detection", "configs", f"{config}.json")) as f:
            ranges = json.load(f)["class_range"]
        if isinstance(ranges, dict) and all(isinstance(v, (int, float)) for v in ranges.values()):
            return dict(ranges)
    except (OSError, ValueError, KeyError, TypeError):
        pass
    from nuscenes.eval.common.config import config_factory  # the file changed shape: ask the devkit itself

    return dict(config_factory(config).class_range)


@lru_cache(maxsize=None)
def detection_vocabulary() -> Tuple[Tuple[str, ...], Tuple[str, ...]]:
    """(``DETECTION_NAMES``, ``ATTRIBUTE_NAMES``) of ``nuscenes.eval.detection.constants``: the names the devkit's
    loader asserts a submission's boxes against."""
    keys = ["DETECTION_NAMES", "ATTRIBUTE_NAMES"]
    try:
        values = _top_level_values(_devkit_file("eval", "detection", "constants.py"), keys)
        if all(isinstance(v, list) and all(isinstance(n, str) for n in v) for v in values.values()):
            return tuple(values[keys[0]]), tuple(values[keys[1]])
    except (OSError, SyntaxError, KeyError, NameError, TypeError, ValueError):
        pass
    from nuscenes.eval.detection import constants  # the source changed shape: ask the devkit itself

    return tuple(constants.DETECTION_NAMES), tuple(constants.ATTRIBUTE_NAMES)
