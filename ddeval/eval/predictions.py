"""The predictions file: format, validation, atomic writing and loading.

A predictions file is JSON (never pickle)::

    {"meta": {...}, "results": {sample_token: {...}, ...}}

``meta`` (all keys required):

* ``schema`` = ``"ddeval.predictions"`` and ``schema_version`` = ``1`` (an int);
* ``frame`` = ``"lidar"``: plan, candidates, map and motion are in the current keyframe's LIDAR_TOP frame
  (x right, y forward, metres);
* ``dt`` = ``0.5`` (seconds between waypoints), ``horizon`` = ``6`` (plan waypoints, 3 s) and ``motion_horizon`` = 12
  (agent waypoints, 6 s);
* ``model`` (str), ``checkpoint`` (str or null), ``config`` (str or null);
* ``inputs`` = ``{"camera": bool, "ego_status": bool, "command": bool, "command_source": str}`` where
  ``command_source`` is ``"gt_future"`` (derived from the GT future, SparseDrive / DiffusionDrive), ``"navigation"``
  (a route, not derived from the GT) or ``"none"`` (must be ``"none"`` exactly when ``command`` is false).

``meta.tasks`` (optional): the parts the file carries, a non-empty list of distinct names from ``TASKS`` =
``["planning", "detection", "map", "motion"]`` ("motion" needs "detection"), e.g. ``["detection", "map"]`` for a
perception-only (stage-1) model. ``plan`` is required in every result exactly when "planning" is listed; a result
field of an unlisted task (plan / candidates / scores / command belong to "planning") is rejected. A file without
``tasks`` (every file written before it existed) means ``["planning", ...the parts its results carry]``;
:attr:`Predictions.tasks` gives the effective list either way.

Each result (one per sample token):

* ``plan`` (required when "planning" is in the tasks, i.e. always for a file without ``tasks``): (T, 2) absolute
  waypoints, T = ``meta.horizon``;
* ``candidates`` (optional): (M, T, 2) absolute candidate trajectories, with ``scores`` (M,) when given;
* ``command`` (optional): the driving command the planner used, an int index 0 = right, 1 = left, 2 = straight, or
  the one-hot list [right, left, straight]; it is stored as the index;
* ``detection`` (optional): list of boxes in the **nuScenes submission format, global frame** (what the devkit's
  ``DetectionEval`` reads): ``translation`` (3), ``size`` (3, w l h, > 0), ``rotation`` (4, quaternion w x y z),
  ``velocity`` (2, m/s, global), ``detection_name``, ``detection_score``, ``attribute_name`` ('' allowed); at most
  500 boxes. ``ddeval.metrics.submission.lidar_boxes_to_submission`` converts lidar-frame boxes with the sample's poses;
* ``map`` (optional): list of ``{"label": "ped_crossing" | "divider" | "boundary", "points": (N >= 2, 2), "score"}``,
  lidar frame;
* ``motion`` (optional, needs ``detection``): ``{"trajectories": (D, K, 12, 2), "probabilities": (D, K)}`` with
  D = len(detection): row i is the forecast of detection box i (absolute waypoints, lidar frame, 0.5 s apart).

``load_predictions`` rejects a bad file with one :class:`~ddeval.errors.InputError` line naming the token, the field,
what was expected and what was found. ``write_predictions`` validates the same way before writing, writes to a
temporary name in the destination folder and renames it, so a failure never leaves a partial file.
"""
from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import dataclass
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from ddeval.data.nuscenes_tables import detection_vocabulary
from ddeval.errors import InputError
from ddeval.fileio import atomic_write_json, OutputExistsError
from ddeval.vocab import COMMANDS, MAP_CLASSES

__all__ = ["SCHEMA", "SCHEMA_VERSION", "TASKS", "MAP_CLASSES", "COMMANDS", "COMMAND_SOURCES", "DETECTION_KEYS",
           "SamplePrediction", "Predictions", "validate_meta", "validate_result", "load_predictions",
           "write_predictions", "make_meta"]

log = logging.getLogger("ddeval")

SCHEMA = "ddeval.predictions"
SCHEMA_VERSION = 1
FRAME = "lidar"
DT = 0.5
HORIZON = 6
MOTION_HORIZON = 12
MAX_BOXES = 500  # nuScenes DetectionConfig.max_boxes_per_sample (detection_cvpr_2019)
COMMAND_SOURCES: Tuple[str, ...] = ("gt_future", "navigation", "none")
DETECTION_KEYS: Tuple[str, ...] = ("translation", "size", "rotation", "velocity", "detection_name",
                                   "detection_score", "attribute_name")
RESULT_KEYS: Tuple[str, ...] = ("plan", "candidates", "scores", "command", "detection", "map", "motion")
TASKS: Tuple[str, ...] = ("planning", "detection", "map", "motion")
#: result fields of each task (a field of a task the file's ``meta.tasks`` does not list is rejected)
TASK_FIELDS: Dict[str, Tuple[str, ...]] = {"planning": ("plan", "candidates", "scores", "command"),
                                           "detection": ("detection",), "map": ("map",), "motion": ("motion",)}


# ------------------------------------------------------------------------------------------ records
@dataclass
class SamplePrediction:
    """One validated result, as numpy arrays (float64).

    Attributes:
        plan: (T, 2) absolute waypoints, lidar frame, m; None in a file without the "planning" task.
        candidates: (M, T, 2) or None.
        scores: (M,) or None.
        command: 0 = right, 1 = left, 2 = straight, or None.
        detection: list of submission dicts (global frame) or None; ``sample_token`` is not stored.
        map_labels / map_points / map_scores: (P,) label strings, P arrays (N_i, 2) lidar frame, (P,) scores; None
            when the result has no ``map``.
        motion_trajectories: (D, K, 12, 2) or None; motion_probabilities: (D, K) or None.
    """

    plan: Optional[np.ndarray] = None
    candidates: Optional[np.ndarray] = None
    scores: Optional[np.ndarray] = None
    command: Optional[int] = None
    detection: Optional[List[Dict[str, Any]]] = None
    map_labels: Optional[List[str]] = None
    map_points: Optional[List[np.ndarray]] = None
    map_scores: Optional[np.ndarray] = None
    motion_trajectories: Optional[np.ndarray] = None
    motion_probabilities: Optional[np.ndarray] = None

    def to_json(self) -> Dict[str, Any]:
        """The JSON form written to the file (lists of floats)."""
        out: Dict[str, Any] = {} if self.plan is None else {"plan": self.plan.tolist()}
        if self.candidates is not None:
            out["candidates"] = self.candidates.tolist()
        if self.scores is not None:
            out["scores"] = self.scores.tolist()
        if self.command is not None:
            out["command"] = int(self.command)
        if self.detection is not None:
            out["detection"] = [dict(d) for d in self.detection]
        if self.map_labels is not None:
            out["map"] = [{"label": lab, "points": pts.tolist(), "score": float(s)}
                          for lab, pts, s in zip(self.map_labels, self.map_points, self.map_scores)]
        if self.motion_trajectories is not None:
            out["motion"] = {"trajectories": self.motion_trajectories.tolist(),
                             "probabilities": self.motion_probabilities.tolist()}
        return out


@dataclass
class Predictions:
    """A validated predictions file.

    Attributes:
        meta: the ``meta`` block (validated).
        results: sample token -> :class:`SamplePrediction`, in file order.
        missing: expected tokens the file does not have (only with ``allow_missing=True``).
        path: where it was loaded from (None when built in memory).
    """

    meta: Dict[str, Any]
    results: Dict[str, SamplePrediction]
    missing: Tuple[str, ...] = ()
    path: Optional[str] = None

    @property
    def tasks(self) -> List[str]:
        """The file's tasks: ``meta.tasks``, or for a file without it "planning" + the parts its results carry."""
        if "tasks" in self.meta:
            return list(self.meta["tasks"])
        return _carried_tasks(self.results.values())

    @property
    def tokens(self) -> List[str]:
        """Sample tokens in file order."""
        return list(self.results)

    def plans(self, tokens: Optional[Sequence[str]] = None) -> np.ndarray:
        """(N, T, 2) planned waypoints for ``tokens`` (default: all, file order)."""
        tokens = self.tokens if tokens is None else tokens
        if any(self.results[t].plan is None for t in tokens):
            raise InputError(str(self.path or "predictions"), "plans (meta.tasks with 'planning')",
                             f"tasks {self.tasks}")
        return np.stack([self.results[t].plan for t in tokens]) if tokens else np.zeros((0, self.meta["horizon"], 2))

    def commands(self, tokens: Optional[Sequence[str]] = None) -> Optional[np.ndarray]:
        """(N,) command indices, or None when any result lacks ``command``."""
        tokens = self.tokens if tokens is None else tokens
        cmds = [self.results[t].command for t in tokens]
        return None if any(c is None for c in cmds) else np.asarray(cmds, dtype=int)

    def detection_submission(self) -> Dict[str, Any]:
        """The nuScenes detection submission dict ``{"meta", "results"}`` of every result that has ``detection``."""
        inputs = self.meta.get("inputs", {})
        meta = {"use_camera": bool(inputs.get("camera", False)), "use_lidar": False, "use_radar": False,
                "use_map": False, "use_external": False}
        res = {tok: [dict(d, sample_token=tok) for d in r.detection]
               for tok, r in self.results.items() if r.detection is not None}
        return {"meta": meta, "results": res}


# ------------------------------------------------------------------------------------------ checks
def _fail(where: str, expected: str, found: Any, fix: Optional[str] = None) -> None:
    raise InputError(where, expected, _short(found), fix)


def _short(value: Any, limit: int = 80) -> str:
    """A one-line, bounded description of a received value."""
    text = value if isinstance(value, str) else repr(value)  # user strings are repr()'d by the caller
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _array(value: Any, where: str, shape: Sequence[Optional[int]], what: str) -> np.ndarray:
    """``value`` as a finite float64 array of ``shape`` (None = any size); anything else raises InputError."""
    spec = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
    if isinstance(value, (str, bytes, dict)) or value is None:
        _fail(where, f"{what} {spec} numbers", f"<{type(value).__name__}> {_short(value)}")
    try:
        arr = np.asarray(value)
    except (ValueError, TypeError):
        _fail(where, f"{what} {spec} numbers", "<ragged nested lists>")
    if arr.dtype == object:
        _fail(where, f"{what} {spec} numbers", "<ragged or mixed nested lists>")
    if arr.dtype.kind not in "iuf":  # bool, str, bytes...
        kind = {"b": "true/false", "U": "string", "S": "bytes"}.get(arr.dtype.kind, str(arr.dtype))
        _fail(where, f"{what} {spec} numbers", f"<{kind} values>")
    if arr.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, arr.shape)):
        _fail(where, f"{what} of shape {spec}", f"shape {tuple(arr.shape)}")
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        _fail(where, "finite numbers (no NaN / Inf)", f"{arr[tuple(bad)]} at index {tuple(int(i) for i in bad)}")
    return arr


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        _fail(where, "a number", f"<{type(value).__name__}> {_short(value)}")
    if not math.isfinite(value):
        _fail(where, "a finite number", value)
    return float(value)


def _carried_tasks(records: Iterable[SamplePrediction]) -> List[str]:
    """The tasks of a file without ``meta.tasks``: planning, then the perception parts any result carries."""
    records = list(records)
    has = {"detection": any(r.detection is not None for r in records),
           "map": any(r.map_labels is not None for r in records),
           "motion": any(r.motion_trajectories is not None for r in records)}
    return ["planning"] + [t for t in TASKS[1:] if has[t]]


def make_meta(model: str, checkpoint: Optional[str] = None, config: Optional[str] = None, camera: bool = True,
              ego_status: bool = False, command: bool = True, command_source: str = "gt_future",
              tasks: Optional[Sequence[str]] = None, **extra: Any) -> Dict[str, Any]:
    """A complete ``meta`` block with the fixed fields filled in (frame, dt, horizons, schema); ``tasks`` (e.g.
    ``["detection", "map"]``) is written only when given (without it the file means planning + what it carries)."""
    meta = {"schema": SCHEMA, "schema_version": SCHEMA_VERSION, "frame": FRAME, "dt": DT, "horizon": HORIZON,
            "motion_horizon": MOTION_HORIZON, "model": model, "checkpoint": checkpoint, "config": config,
            "inputs": {"camera": camera, "ego_status": ego_status, "command": command,
                       "command_source": command_source}}
    if tasks is not None:
        meta["tasks"] = list(tasks)
    meta.update(extra)
    return meta


def _tasks(value: Any, where: str) -> List[str]:
    if not isinstance(value, list) or not value or not all(isinstance(t, str) for t in value):
        _fail(where, f"a non-empty list of task names from {list(TASKS)}", repr(value))
    unknown = [t for t in value if t not in TASKS]
    if unknown:
        _fail(where, f"task names from {list(TASKS)}", f"unknown {unknown}")
    if len(set(value)) != len(value):
        _fail(where, "distinct task names", repr(value))
    if "motion" in value and "detection" not in value:
        _fail(where, "'detection' with 'motion' (motion row i forecasts detection box i)", repr(value))
    return list(value)


def validate_meta(meta: Any, source: str = "predictions") -> Dict[str, Any]:
    """Check a ``meta`` block; returns a copy. Raises InputError naming the field."""
    if not isinstance(meta, Mapping):
        _fail(f"{source}: meta", "a JSON object", f"<{type(meta).__name__}>")
    m = dict(meta)
    for key in ("schema", "schema_version", "frame", "dt", "horizon", "motion_horizon", "model", "checkpoint",
                "config", "inputs"):
        if key not in m:
            _fail(f"{source}: meta.{key}", "present", "<missing>", "see docs/predictions.md for the meta block")
    if m["schema"] != SCHEMA:
        _fail(f"{source}: meta.schema", repr(SCHEMA), repr(m["schema"]))
    if m["schema_version"] != SCHEMA_VERSION or isinstance(m["schema_version"], bool):
        _fail(f"{source}: meta.schema_version", f"{SCHEMA_VERSION} (this ddeval reads version {SCHEMA_VERSION})",
              m["schema_version"])
    if m["frame"] != FRAME:
        _fail(f"{source}: meta.frame", f"{FRAME!r} (current LIDAR_TOP frame, x right, y forward)", repr(m["frame"]),
              "convert the trajectories with ddeval.geometry before writing")
    if _number(m["dt"], f"{source}: meta.dt") != DT:
        _fail(f"{source}: meta.dt", f"{DT} s", m["dt"], "resample the waypoints to 2 Hz")
    for key, want in (("horizon", HORIZON), ("motion_horizon", MOTION_HORIZON)):
        if m[key] != want or isinstance(m[key], bool):
            _fail(f"{source}: meta.{key}", str(want), repr(m[key]))
    if not isinstance(m["model"], str) or not m["model"]:
        _fail(f"{source}: meta.model", "a non-empty string", repr(m["model"]))
    for key in ("checkpoint", "config"):
        if m[key] is not None and not isinstance(m[key], str):
            _fail(f"{source}: meta.{key}", "a string or null", repr(m[key]))
    inputs = m["inputs"]
    if not isinstance(inputs, Mapping):
        _fail(f"{source}: meta.inputs", "an object {camera, ego_status, command, command_source}", repr(inputs))
    for key in ("camera", "ego_status", "command"):
        if not isinstance(inputs.get(key), bool):
            _fail(f"{source}: meta.inputs.{key}", "true or false", repr(inputs[key]) if key in inputs else "<missing>")
    src = inputs.get("command_source")
    if src not in COMMAND_SOURCES:
        _fail(f"{source}: meta.inputs.command_source", f"one of {list(COMMAND_SOURCES)}", repr(src))
    if (src == "none") == inputs["command"]:
        _fail(f"{source}: meta.inputs.command_source", "'none' exactly when inputs.command is false",
              f"command={inputs['command']}, command_source={src!r}")
    m["inputs"] = dict(inputs)
    if "tasks" in m:
        m["tasks"] = _tasks(m["tasks"], f"{source}: meta.tasks")
    return m


def _command(value: Any, where: str) -> int:
    if isinstance(value, int) and not isinstance(value, bool):
        if value not in (0, 1, 2):
            _fail(where, "index 0 (right), 1 (left) or 2 (straight)", repr(value))
        return value
    arr = _array(value, where, (3,), "one-hot [right, left, straight]")
    if not (np.isin(arr, (0.0, 1.0)).all() and arr.sum() == 1):
        _fail(where, "a one-hot [right, left, straight] or an index 0..2", repr(value))
    return int(arr.argmax())


def _detection(value: Any, where: str, token: str) -> List[Dict[str, Any]]:
    names, attrs = detection_vocabulary()  # the devkit's (its loader asserts them)
    if not isinstance(value, list):
        _fail(where, "a list of nuScenes submission boxes", f"<{type(value).__name__}>")
    if len(value) > MAX_BOXES:
        _fail(where, f"at most {MAX_BOXES} boxes (devkit max_boxes_per_sample)", f"{len(value)} boxes")
    out = []
    for i, box in enumerate(value):
        w = f"{where}[{i}]"
        if not isinstance(box, Mapping):
            _fail(w, "an object with " + ", ".join(DETECTION_KEYS), f"<{type(box).__name__}>")
        keys = set(box) - {"sample_token"}
        if keys != set(DETECTION_KEYS):
            missing, extra = sorted(set(DETECTION_KEYS) - keys), sorted(keys - set(DETECTION_KEYS))
            _fail(w, "keys " + ", ".join(DETECTION_KEYS), f"missing {missing}, extra {extra}")
        if "sample_token" in box and box["sample_token"] != token:
            _fail(f"{w}.sample_token", repr(token), repr(box["sample_token"]))
        rec = {k: _array(box[k], f"{w}.{k}", (n,), k).tolist()
               for k, n in (("translation", 3), ("size", 3), ("rotation", 4), ("velocity", 2))}
        if min(rec["size"]) <= 0:
            _fail(f"{w}.size", "positive w, l, h in metres", rec["size"])
        if box["detection_name"] not in names:
            _fail(f"{w}.detection_name", f"one of {list(names)}", repr(box["detection_name"]))
        if box["attribute_name"] not in attrs and box["attribute_name"] != "":
            _fail(f"{w}.attribute_name", f"'' or one of {list(attrs)}", repr(box["attribute_name"]))
        rec["detection_name"] = box["detection_name"]
        rec["detection_score"] = _number(box["detection_score"], f"{w}.detection_score")
        rec["attribute_name"] = box["attribute_name"]
        out.append(rec)
    return out


def _map(value: Any, where: str) -> Tuple[List[str], List[np.ndarray], np.ndarray]:
    if not isinstance(value, list):
        _fail(where, "a list of {label, points, score}", f"<{type(value).__name__}>")
    labels, points, scores = [], [], []
    for i, el in enumerate(value):
        w = f"{where}[{i}]"
        if not isinstance(el, Mapping) or set(el) != {"label", "points", "score"}:
            _fail(w, "an object with exactly label, points, score",
                  sorted(el) if isinstance(el, Mapping) else f"<{type(el).__name__}>")
        if el["label"] not in MAP_CLASSES:
            _fail(f"{w}.label", f"one of {list(MAP_CLASSES)}", repr(el["label"]))
        pts = _array(el["points"], f"{w}.points", (None, 2), "polyline")
        if len(pts) < 2:
            _fail(f"{w}.points", "at least 2 points", f"{len(pts)} point(s)")
        labels.append(el["label"])
        points.append(pts)
        scores.append(_number(el["score"], f"{w}.score"))
    return labels, points, np.asarray(scores, dtype=np.float64)


def validate_result(token: str, result: Any, meta: Mapping[str, Any], source: str = "predictions"
                    ) -> SamplePrediction:
    """Check one result against ``meta`` (and its ``tasks``); returns it as a :class:`SamplePrediction`."""
    where = f"{source}: results[{token!r}]"
    tasks = meta.get("tasks")
    planning = tasks is None or "planning" in tasks
    if not isinstance(result, Mapping):
        _fail(where, "an object with at least 'plan'" if planning else "an object", f"<{type(result).__name__}>")
    extra = sorted(set(result) - set(RESULT_KEYS))
    if extra:
        _fail(where, "only the fields " + ", ".join(RESULT_KEYS), f"unknown field(s) {extra}")
    if tasks is not None:
        unlisted = [k for task in TASKS if task not in tasks for k in TASK_FIELDS[task] if k in result]
        if unlisted:
            _fail(where, f"only the fields of meta.tasks {tasks}", f"field(s) {unlisted} of unlisted task(s)",
                  "add the task to meta.tasks or drop the field")
    t = meta["horizon"]
    rec = SamplePrediction()
    if planning:
        if "plan" not in result:
            claim = "meta.tasks includes 'planning'" if tasks is not None else "a file without meta.tasks plans"
            _fail(f"{where}.plan", f"({t}, 2) absolute waypoints ({claim})", "<missing>",
                  "a perception-only file sets meta.tasks, e.g. ['detection', 'map']")
        rec.plan = _array(result["plan"], f"{where}.plan", (t, 2), "waypoints")
    if result.get("candidates") is not None:
        rec.candidates = _array(result["candidates"], f"{where}.candidates", (None, t, 2), "candidates")
    if result.get("scores") is not None:
        if rec.candidates is None:
            _fail(f"{where}.scores", "to come with 'candidates'", "scores without candidates")
        rec.scores = _array(result["scores"], f"{where}.scores", (len(rec.candidates),), "scores")
    if result.get("command") is not None:
        rec.command = _command(result["command"], f"{where}.command")
    if result.get("detection") is not None:
        rec.detection = _detection(result["detection"], f"{where}.detection", token)
    if result.get("map") is not None:
        rec.map_labels, rec.map_points, rec.map_scores = _map(result["map"], f"{where}.map")
    if result.get("motion") is not None:
        mo = result["motion"]
        if rec.detection is None:
            _fail(f"{where}.motion", "to come with 'detection' (row i forecasts detection box i)", "no detection")
        if not isinstance(mo, Mapping) or set(mo) != {"trajectories", "probabilities"}:
            _fail(f"{where}.motion", "an object with exactly trajectories, probabilities",
                  sorted(mo) if isinstance(mo, Mapping) else f"<{type(mo).__name__}>")
        d = len(rec.detection)
        rec.motion_trajectories = _array(mo["trajectories"], f"{where}.motion.trajectories",
                                         (d, None, meta["motion_horizon"], 2), "trajectories")
        k = rec.motion_trajectories.shape[1]
        rec.motion_probabilities = _array(mo["probabilities"], f"{where}.motion.probabilities", (d, k),
                                          "probabilities")
    return rec


def _check_tokens(tokens: Iterable[str], expected: Optional[Iterable[str]], allow_missing: bool,
                  source: str) -> Tuple[str, ...]:
    """Compare the file's tokens with the expected ones; returns the missing ones (allowed) or raises."""
    if expected is None:
        return ()
    have, want = list(tokens), list(expected)
    have_set, want_set = set(have), set(want)
    extra = [t for t in have if t not in want_set]
    if extra:
        _fail(f"{source}: results", f"only the {len(want_set)} expected sample tokens",
              f"{len(extra)} unexpected token(s), first {extra[0]!r}", "score against the split the file was made for")
    missing = tuple(t for t in want if t not in have_set)
    if missing and not allow_missing:
        _fail(f"{source}: results", f"all {len(want_set)} expected sample tokens",
              f"{len(missing)} missing, first {missing[0]!r}", "pass allow_missing=True to score the others")
    if missing:
        log.warning("%s: %d of %d expected sample tokens are missing and are not scored", source, len(missing),
                    len(want_set))
    return missing


def _validate(data: Any, source: str, expected_tokens: Optional[Iterable[str]], allow_missing: bool
              ) -> Predictions:
    if not isinstance(data, Mapping) or set(data) != {"meta", "results"}:
        _fail(source, "a JSON object with exactly 'meta' and 'results'",
              sorted(data) if isinstance(data, Mapping) else f"<{type(data).__name__}>")
    meta = validate_meta(data["meta"], source)
    results = data["results"]
    if not isinstance(results, Mapping):
        _fail(f"{source}: results", "an object keyed by sample token", f"<{type(results).__name__}>")
    for tok in results:
        if not isinstance(tok, str) or not tok:
            _fail(f"{source}: results", "non-empty string sample tokens", repr(tok))
    missing = _check_tokens(results.keys(), expected_tokens, allow_missing, source)
    recs = {tok: validate_result(tok, res, meta, source) for tok, res in results.items()}
    return Predictions(meta=meta, results=recs, missing=missing)


# ------------------------------------------------------------------------------------------ file I/O
def _reject_constant(name: str) -> float:
    raise ValueError(f"non-standard JSON constant {name}")


def load_predictions(path: str, expected_tokens: Optional[Iterable[str]] = None,
                     allow_missing: bool = False) -> Predictions:
    """Read and validate a predictions file.

    Args:
        path: the JSON file.
        expected_tokens: the sample tokens being scored; extra tokens are an error, and so are missing ones unless
            ``allow_missing`` (then ``Predictions.missing`` lists them and a warning says how many).
        allow_missing: accept a file that covers only part of ``expected_tokens``.

    Raises:
        InputError: one line naming the token, the field, the expectation and what was found.
    """
    source = str(path)
    try:
        with open(path, "r", encoding="utf-8") as f:
            data = json.load(f, parse_constant=_reject_constant)
    except FileNotFoundError:
        _fail(source, "an existing predictions file", "no such file")
    except IsADirectoryError:
        _fail(source, "a predictions file (JSON)", "a directory")
    except OSError as exc:
        _fail(source, "a readable predictions file", exc.strerror or type(exc).__name__)
    except (UnicodeDecodeError, ValueError) as exc:  # JSONDecodeError is a ValueError
        _fail(source, "a JSON predictions file", f"<not JSON: {' '.join(str(exc).split())}>")
    preds = _validate(data, source, expected_tokens, allow_missing)
    preds.path = source
    return preds


def _to_jsonable(value: Any) -> Any:
    """numpy / torch containers -> plain lists and floats (validation happens afterwards)."""
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k) if not isinstance(k, str) else k: _to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_jsonable(v) for v in value]
    return value


def write_predictions(path: str, meta: Mapping[str, Any], results: Mapping[str, Mapping[str, Any]],
                      overwrite: bool = False) -> Predictions:
    """Validate and write a predictions file atomically (temporary name in the same folder, then rename).

    Args:
        path: destination ``.json``.
        meta: the meta block; ``schema`` / ``schema_version`` are filled in when absent (see :func:`make_meta`).
        results: sample token -> result dict (numpy arrays, torch tensors or lists).
        overwrite: replace an existing file.

    Returns:
        The validated :class:`Predictions` (as :func:`load_predictions` would read it back).

    Raises:
        OutputExistsError: ``path`` exists and ``overwrite`` is False.
        InputError: the content is invalid; nothing is written.
    """
    if os.path.exists(path) and not overwrite:
        raise OutputExistsError(str(path))
    meta = {"schema": SCHEMA, "schema_version": SCHEMA_VERSION, **_to_jsonable(dict(meta))}
    data = {"meta": meta, "results": _to_jsonable(dict(results))}
    preds = _validate(data, str(path), None, False)
    payload = {"meta": preds.meta, "results": {tok: r.to_json() for tok, r in preds.results.items()}}
    atomic_write_json(path, payload, allow_nan=False, separators=(",", ":"))
    preds.path = str(path)
    return preds
