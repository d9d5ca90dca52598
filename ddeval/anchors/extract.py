"""Info records (SparseDrive schema) -> the per-kind sample matrices that the anchor k-means clusters.

All selections follow SparseDrive's ``tools/kmeans/kmeans_*.py`` (spec/data.md §4), on infos sorted by
``timestamp`` as SparseDrive's dataset sorts them:

* plan: samples whose 6 ``gt_ego_fut_masks`` are all 1; ego future = cumsum of the per-step offsets
  ``gt_ego_fut_trajs`` (absolute waypoints of the lidar origin, current lidar frame, x right / y forward, m);
  grouped by ``argmax(gt_ego_fut_cmd)`` (0 right, 1 left, 2 straight).
* motion: boxes whose ``gt_names`` is one of the 10 detection classes, whose 12 ``gt_agent_fut_masks`` are all 1
  and whose centre is < 55 m from the lidar origin in x-y; future = cumsum of ``gt_agent_fut_trajs`` (relative to
  the box centre), rotated by −yaw into the agent frame (x along the box heading, y to its left, m).
* det: the (x, y, z) centres of *all* boxes (any name, no lidar-point filter) with x-y distance < 55 m.
* map: the mean of the raw vertices of every polyline of every label in ``map_annos`` (lidar frame, m).

Info files are read by :func:`ddeval.data.info_file.load_infos`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, List, Mapping, Sequence, Tuple

import numpy as np

from ddeval.data.info_file import INFOS_FIX as _FIX
from ddeval.errors import InputError
from ddeval.vocab import AGENT_STEPS, COMMANDS, DETECTION_CLASSES, EGO_STEPS

#: Boxes / agents are kept when sqrt(x² + y²) < this many metres (strict, as SparseDrive).
RANGE_M = 55.0

#: Fields each kind reads from every info record.
REQUIRED_FIELDS: Dict[str, Tuple[str, ...]] = {
    "plan": ("gt_ego_fut_trajs", "gt_ego_fut_masks", "gt_ego_fut_cmd"),
    "motion": ("gt_boxes", "gt_names", "gt_agent_fut_trajs", "gt_agent_fut_masks"),
    "det": ("gt_boxes",),
    "map": ("map_annos",),
}



@dataclass(frozen=True)
class Groups:
    """Samples of one anchor kind, split into the groups that are clustered separately.

    Attributes:
        kind: "plan", "motion", "det" or "map".
        names: group names (commands, classes, or a single "all").
        data: per group an (n_g, ...) float64 array (plan (n, 6, 2), motion (n, 12, 2), det (n, 3), map (n, 2)).
        stats: counts of what was looked at and what was left out, e.g. {"infos": 323, "skipped_mask": 12}.
    """

    kind: str
    names: Tuple[str, ...]
    data: Tuple[np.ndarray, ...]
    stats: Dict[str, int]

    def counts(self) -> Dict[str, int]:
        """Number of samples per group name."""
        return {n: int(len(d)) for n, d in zip(self.names, self.data)}


def check_fields(infos: Sequence[Mapping[str, Any]], kind: str) -> None:
    """Raise an :class:`InputError` naming the first info that lacks a field ``kind`` needs."""
    need = REQUIRED_FIELDS[kind]
    if len(infos) == 0:
        raise InputError("infos", "at least one info record", "an empty 'infos' list", _FIX)
    for i, info in enumerate(infos):
        missing = [f for f in need if f not in info]
        if missing:
            raise InputError(f"{_where(info, i)} ({kind} anchors)", f"fields {list(need)}",
                             f"missing {missing}; has {sorted(info)}", _FIX)


def extract(infos: Sequence[Mapping[str, Any]], kind: str, range_m: float = RANGE_M) -> Groups:
    """Dispatch to the extractor of ``kind`` ("plan", "motion", "det" or "map") after checking fields."""
    if kind not in REQUIRED_FIELDS:
        raise InputError("anchor kind", f"one of {sorted(REQUIRED_FIELDS)}", repr(kind))
    check_fields(infos, kind)
    if kind == "plan":
        return extract_plan(infos)
    if kind == "motion":
        return extract_motion(infos, range_m)
    if kind == "det":
        return extract_det(infos, range_m)
    return extract_map(infos)


# ----------------------------------------------------------------------------------------------------------------
# per kind


def extract_plan(infos: Sequence[Mapping[str, Any]]) -> Groups:
    """Absolute ego futures (n, 6, 2) per command, lidar frame (x right, y forward), metres.

    A sample is kept iff all 6 mask values are 1; its waypoints are ``cumsum(gt_ego_fut_trajs)``.
    """
    groups: List[List[np.ndarray]] = [[] for _ in COMMANDS]
    skipped = 0
    for i, info in enumerate(infos):
        offsets = _array(info, i, "gt_ego_fut_trajs", (EGO_STEPS, 2))
        mask = _array(info, i, "gt_ego_fut_masks", (EGO_STEPS,))
        cmd = _command(info, i)
        if not np.all(mask == 1):
            skipped += 1
            continue
        groups[cmd].append(np.cumsum(offsets, axis=0))
    data = tuple(_stack(g, (EGO_STEPS, 2)) for g in groups)
    return Groups("plan", COMMANDS, data, {"infos": len(infos), "skipped_incomplete_future": skipped})


def extract_motion(infos: Sequence[Mapping[str, Any]], range_m: float = RANGE_M) -> Groups:
    """Agent-frame futures (n, 12, 2) per detection class (x along the box heading, y to its left), metres."""
    groups: List[List[np.ndarray]] = [[] for _ in DETECTION_CLASSES]
    stats = {"infos": len(infos), "boxes": 0, "other_names": 0, "out_of_range": 0, "incomplete_future": 0}
    for i, info in enumerate(infos):
        boxes = _boxes(info, i)
        n = len(boxes)
        if n == 0:
            continue
        names = np.asarray(info["gt_names"]).reshape(-1)
        offsets = _array(info, i, "gt_agent_fut_trajs", (n, AGENT_STEPS, 2))
        masks = _array(info, i, "gt_agent_fut_masks", (n, AGENT_STEPS))
        if len(names) != n:
            raise InputError(f"{_where(info, i)} field 'gt_names'", f"{n} names (one per gt_boxes row)",
                             f"{len(names)}", _FIX)
        labels = np.array([DETECTION_CLASSES.index(s) if s in DETECTION_CLASSES else -1 for s in names.tolist()],
                          dtype=np.int64)
        in_range = np.hypot(boxes[:, 0], boxes[:, 1]) < range_m
        full = np.all(masks == 1, axis=1)
        stats["boxes"] += n
        stats["other_names"] += int((labels < 0).sum())
        stats["out_of_range"] += int(((labels >= 0) & ~in_range).sum())
        stats["incomplete_future"] += int(((labels >= 0) & in_range & ~full).sum())
        keep = (labels >= 0) & in_range & full
        if not np.any(keep):
            continue
        trajs = to_agent_frame(np.cumsum(offsets[keep], axis=1), boxes[keep, 6])
        for c in np.unique(labels[keep]):
            groups[int(c)].append(trajs[labels[keep] == c])
    data = tuple(_concat(g, (AGENT_STEPS, 2)) for g in groups)
    return Groups("motion", DETECTION_CLASSES, data, stats)


def extract_det(infos: Sequence[Mapping[str, Any]], range_m: float = RANGE_M) -> Groups:
    """Box centres (n, 3) [x, y, z] in the lidar frame, metres, of every box with x-y distance < range_m."""
    parts = []
    total = 0
    for i, info in enumerate(infos):
        boxes = _boxes(info, i)
        total += len(boxes)
        parts.append(boxes[np.hypot(boxes[:, 0], boxes[:, 1]) < range_m, :3])
    data = _concat(parts, (3,))
    return Groups("det", ("all",), (data,), {"infos": len(infos), "boxes": total,
                                            "out_of_range": total - len(data)})


def extract_map(infos: Sequence[Mapping[str, Any]]) -> Groups:
    """Mean vertex (n, 2) of every map polyline (all labels), lidar frame, metres.

    Polylines without vertices have no mean; they are counted in ``stats['empty_polylines']`` and left out.
    """
    means = []
    empty = 0
    for i, info in enumerate(infos):
        annos = info["map_annos"]
        if not isinstance(annos, Mapping):
            raise InputError(f"{_where(info, i)} field 'map_annos'", "a dict {label: list of (n, 2) arrays}",
                             type(annos).__name__, _FIX)
        for label, lines in annos.items():
            for line in lines:
                pts = np.asarray(line, dtype=np.float64)
                if pts.ndim != 2 or pts.shape[1] < 2:
                    raise InputError(f"{_where(info, i)} map_annos[{label!r}]", "(n, 2) polylines",
                                     f"an array of shape {pts.shape}", _FIX)
                if len(pts) == 0:
                    empty += 1
                    continue
                means.append(pts[:, :2].mean(axis=0))
    data = _stack(means, (2,))
    return Groups("map", ("all",), (data,), {"infos": len(infos), "polylines": len(data),
                                            "empty_polylines": empty})


def to_agent_frame(points: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Rotate lidar-frame offsets (n, T, 2) by −yaw (n,) into each agent's frame (x along heading, y left)."""
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x, y = points[..., 0], points[..., 1]
    return np.stack([c * x + s * y, -s * x + c * y], axis=-1)


# ----------------------------------------------------------------------------------------------------------------
# field access with clear errors


def _array(info: Mapping[str, Any], i: int, field: str, shape: Tuple[int, ...]) -> np.ndarray:
    """``info[field]`` as float64 of exactly ``shape``."""
    arr = np.asarray(info[field], dtype=np.float64)
    if arr.shape != shape:
        raise InputError(f"{_where(info, i)} field {field!r}", f"shape {shape}", f"shape {arr.shape}", _FIX)
    return arr


def _boxes(info: Mapping[str, Any], i: int) -> np.ndarray:
    """``gt_boxes`` as float64 (N, >=7) [x, y, z, l, w, h, yaw, ...], lidar frame."""
    boxes = np.asarray(info["gt_boxes"], dtype=np.float64)
    if boxes.size == 0:
        return np.zeros((0, 7))
    if boxes.ndim != 2 or boxes.shape[1] < 7:
        raise InputError(f"{_where(info, i)} field 'gt_boxes'", "shape (N, 7) [x, y, z, l, w, h, yaw]",
                         f"shape {boxes.shape}", _FIX)
    return boxes


def _command(info: Mapping[str, Any], i: int) -> int:
    """Index of the one-hot ``gt_ego_fut_cmd`` (0 right, 1 left, 2 straight)."""
    cmd = _array(info, i, "gt_ego_fut_cmd", (len(COMMANDS),))
    if not (np.all((cmd == 0) | (cmd == 1)) and cmd.sum() == 1):
        raise InputError(f"{_where(info, i)} field 'gt_ego_fut_cmd'", "a one-hot [right, left, straight]",
                         f"{cmd.tolist()}", _FIX)
    return int(np.argmax(cmd))


def _where(info: Any, i: int) -> str:
    """'info 12 (token abc)' for messages; ``i`` is the index after sorting by timestamp."""
    token = info.get("token") if isinstance(info, Mapping) else None
    return f"info {i} (token {token})" if token else f"info {i}"


def _describe(obj: Any) -> str:
    return f"a dict with keys {sorted(obj)}" if isinstance(obj, Mapping) else type(obj).__name__


def _stack(items: List[np.ndarray], shape: Tuple[int, ...]) -> np.ndarray:
    return np.stack(items).astype(np.float64) if items else np.zeros((0,) + shape)


def _concat(items: List[np.ndarray], shape: Tuple[int, ...]) -> np.ndarray:
    return np.concatenate(items).astype(np.float64) if items else np.zeros((0,) + shape)
