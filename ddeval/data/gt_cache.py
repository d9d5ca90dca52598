"""The GT cache: per-sample ground truth for scoring, in a safe, versioned format (npz + JSON, never pickle).

Layout (written by ``ddeval create-data``)::

    DIR/gt_cache/index.json     {"format": "ddeval-gt-cache", "format_version": 4, "frame": ..., "splits":
                                 {"train": {"file": "train.npz", "samples": 323, "sha256": ...}, "val": {...}}, ...}
    DIR/gt_cache/<split>.npz    flat arrays (below); loads with ``np.load(allow_pickle=False)``

Everything is in the sample's own (current keyframe) LIDAR_TOP frame: x right, y forward, z up, metres; yaw in
radians (raw nuScenes yaw, as ``gt_boxes``); boxes [x, y, z, l, w, h, yaw] with the geometric centre; except the
``bevplanner_boundary_*`` polylines, which are in the keyframe's **ego** frame (x forward, y left). Samples are
sorted by timestamp (as SparseDrive's dataset sorts its infos). Variable-length parts are stored CSR-style: a flat
array plus offsets, so the file is a handful of arrays whatever the number of samples.

npz arrays (N samples, S = 6 ego steps, T = 12 agent steps):

=======================  ==================  =========================================================================
key                      dtype, shape        meaning
=======================  ==================  =========================================================================
format_version           int64 ()            :data:`FORMAT_VERSION`
token                    str (N,)            sample token
scene_token, scene_name  str (N,)
timestamp                int64 (N,)          µs
ego_fut                  float64 (N, S, 2)   absolute lidar-origin waypoints at +0.5 s .. +3 s (past the scene end the
                                             last one is repeated)
ego_fut_mask             bool (N, S)         waypoint exists
command                  int64 (N,)          0 right, 1 left, 2 straight (derived from the GT future, spec §1.7)
ego_global_xy            float64 (N, 2)      global x, y of the LIDAR_TOP keyframe's ego pose (motion range filter)
lidar2ego_translation    float64 (N, 3)      the keyframe's LIDAR_TOP calibration (info ``lidar2ego_translation``), m
lidar2ego_rotation       float64 (N, 4)      its quaternion [w, x, y, z] (info ``lidar2ego_rotation``); p_ego = R p + t
fut_boxes                float64 (B, 7)      every annotated box of the next keyframes (any class, any number of
                                             points, no range filter), moved into this sample's lidar frame; each
                                             protocol selects its obstacles from them (``select_obstacles``)
fut_box_names            str (B,)            their (mapped) class names; unmapped categories keep their raw name
fut_box_num_lidar_pts    int64 (B,)          the annotation's ``num_lidar_pts`` (SparseDrive: obstacle if > 0)
fut_box_num_radar_pts    int64 (B,)          its ``num_radar_pts`` (BEV-Planner: obstacle if lidar + radar > 0)
fut_box_instance         int64 (B,)          its instance (row in ``instance.json``, as ``instance_inds``)
fut_box_offsets          int64 (N * S + 1,)  boxes of sample i at step t (0 = +0.5 s) are rows
                                             ``fut_box_offsets[i*S+t] : fut_box_offsets[i*S+t+1]``
fut_steps                int64 (N,)          number of future steps with boxes (= ego_fut_mask.sum, within the scene)
fut_box_heading          float64 (B,)        exact BEV heading of each fut_boxes row in this lidar frame: its +x
                                             axis (full-quaternion rotation into this frame) projected, atan2(R10,
                                             R00); fut_boxes' own yaw column is SparseDrive's 2-D route
agent_boxes              float64 (A, 7)      current boxes (all annotations, ``gt_boxes``)
agent_names              str (A,)            mapped names (unmapped categories keep their raw name)
agent_num_lidar_pts      int64 (A,)
agent_num_radar_pts      int64 (A,)
agent_instance           int64 (A,)          instance row in ``instance.json`` (= info ``instance_inds``)
agent_visibility         int64 (A,)          nuScenes visibility bin 1..4 (1 = 0-40 % visible; ST-P3's instance rule)
agent_global_xy          float64 (A, 2)      global annotation centre x, y (motion matching is in the global frame)
agent_fut                float64 (A, T, 2)   absolute future centres (PredictHelper route, spec §1.5); steps past the
                                             last valid one repeat it
agent_fut_mask           bool (A, T)          leading valid steps (valid count = row sum)
agent_fut_yaw            float64 (A, T)      yaw of the future annotations rotated into this lidar frame (VAD's
                                             obstacles); past the last valid step it repeats the last valid one
agent_offsets            int64 (N + 1,)      agents of sample i are rows ``agent_offsets[i] : agent_offsets[i+1]``
<kind>_points            float64 (P, 2)      kind in {ped_crossing, divider, boundary}: raw polyline vertices
                                             (``map_annos`` labels 0 / 1 / 2, not simplified)
<kind>_point_offsets     int64 (L + 1,)      polyline j = points[point_offsets[j] : point_offsets[j+1]]
<kind>_line_offsets      int64 (N + 1,)      polylines of sample i = lines line_offsets[i] : line_offsets[i+1]
bevplanner_boundary_*    see meaning         ``_points`` float32 (P, 2), ``_point_offsets`` (L + 1,), ``_line_offsets``
                                             (N + 1,): BEV-Planner's road boundaries (:mod:`ddeval.data.bevplanner_map`)
                                             in the keyframe's EGO frame, 102.4 m (x) x 50 m (y) ROI, 20 points per
                                             line, float32 as the reference rasterises them; the map kinds' layout
bevplanner_map_fallback  bool (N,)           the patch had no map element: boundaries of BEV-Planner's fixed
                                             fallback pose (boston-seaport) instead
=======================  ==================  =========================================================================

Read with :func:`load_gt_cache`, which checks the format name and version (and the file's SHA-256 against the
index) and returns a :class:`GTCache`; ``cache[i]`` or ``cache[token]`` gives a :class:`GTSample`.
"""
from __future__ import annotations

import hashlib
import io
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Mapping, Sequence, Union

import numpy as np

from ddeval.errors import InputError
from ddeval.fileio import atomic_write, read_json, sha256_file
from ddeval.geometry import pose_matrix
from ddeval.vocab import AGENT_STEPS, COMMANDS, DT_S, EGO_STEPS, MAP_CLASSES

FORMAT = "ddeval-gt-cache"
#: Bump when the arrays or their meaning change; readers refuse other versions.
#: 3: lidar2ego_translation / lidar2ego_rotation, fut_box_heading and BEV-Planner's own boundaries
#: (bevplanner_boundary_*).
#: 4: fut_boxes hold every annotation (v3: >= 1 lidar point) with fut_box_num_lidar_pts / _num_radar_pts /
#: _instance; agent_instance and agent_visibility (each protocol's own obstacle rule).
FORMAT_VERSION = 4
#: The BEV-Planner boundary polylines (ego frame, float32) use the map kinds' CSR layout under this name.
BEV_KIND = "bevplanner_boundary"
FRAME = ("current keyframe LIDAR_TOP frame: x right, y forward, z up, metres; yaw radians; boxes [x, y, z, l, w, "
         "h, yaw] geometric centre")
INDEX_NAME = "index.json"
_FIX = "re-create it with `ddeval create-data --overwrite`"


@dataclass(frozen=True)
class GTSample:
    """Ground truth of one sample (views into the cache arrays; lidar frame, metres, radians).

    Attributes:
        token, scene_token, scene_name: identity; timestamp: µs.
        ego_fut: (6, 2) absolute waypoints; ego_fut_mask: (6,) bool; command: 0 right, 1 left, 2 straight.
        fut_boxes: list over steps t = 0.. (+0.5 s ..) of (M_t, 7) boxes; fut_box_names: matching name arrays;
        fut_box_heading: matching (M_t,) exact lidar-frame BEV headings (``fut_boxes`` keep SparseDrive's yaw);
        fut_box_num_lidar_pts, fut_box_num_radar_pts, fut_box_instance: matching (M_t,) int64 arrays.
        (``fut_boxes`` hold every annotation; a protocol's obstacles are a subset, see ``select_obstacles``.)
        ego_global_xy: (2,) global x, y of the ego pose, m.
        agent_boxes (A, 7), agent_names (A,), agent_num_lidar_pts (A,), agent_num_radar_pts (A,),
        agent_instance (A,) instance rows, agent_visibility (A,) visibility bins 1..4,
        agent_global_xy (A, 2) global centres, agent_fut (A, 12, 2), agent_fut_mask (A, 12),
        agent_fut_yaw (A, 12) lidar-frame yaw of the future boxes.
        ped_crossings, dividers, boundaries: lists of raw (n, 2) polylines (``map_annos`` 0 / 1 / 2).
        lidar2ego_translation (3,), lidar2ego_rotation (4,) [w, x, y, z]: the LIDAR_TOP calibration.
        bevplanner_boundaries: list of float32 (20, 2) polylines, **ego** frame (BEV-Planner's boundary GT);
        bevplanner_map_fallback: True when they come from BEV-Planner's empty-map fallback pose.
    """

    token: str
    scene_token: str
    scene_name: str
    timestamp: int
    ego_fut: np.ndarray
    ego_fut_mask: np.ndarray
    command: int
    ego_global_xy: np.ndarray
    fut_boxes: List[np.ndarray]
    fut_box_names: List[np.ndarray]
    fut_box_heading: List[np.ndarray]
    fut_box_num_lidar_pts: List[np.ndarray]
    fut_box_num_radar_pts: List[np.ndarray]
    fut_box_instance: List[np.ndarray]
    agent_boxes: np.ndarray
    agent_names: np.ndarray
    agent_num_lidar_pts: np.ndarray
    agent_num_radar_pts: np.ndarray
    agent_instance: np.ndarray
    agent_visibility: np.ndarray
    agent_global_xy: np.ndarray
    agent_fut: np.ndarray
    agent_fut_mask: np.ndarray
    agent_fut_yaw: np.ndarray
    ped_crossings: List[np.ndarray]
    boundaries: List[np.ndarray]
    dividers: List[np.ndarray]
    lidar2ego_translation: np.ndarray
    lidar2ego_rotation: np.ndarray
    bevplanner_boundaries: List[np.ndarray]
    bevplanner_map_fallback: bool

    def lidar2ego(self) -> np.ndarray:
        """(4, 4) float64 LIDAR_TOP -> ego transform (p_ego = R p + t)."""
        return pose_matrix(self.lidar2ego_translation, self.lidar2ego_rotation)

    def map_annos(self) -> Dict[int, List[np.ndarray]]:
        """``{0: ped crossings, 1: dividers, 2: boundaries}``: the info record's ``map_annos`` (lidar frame, m)."""
        return {0: self.ped_crossings, 1: self.dividers, 2: self.boundaries}


class GTCache:
    """A loaded GT cache split: the npz arrays (``arrays``), the index metadata (``meta``) and per-sample access.

    ``len(cache)``, ``cache.tokens`` (timestamp order), ``cache.index_of(token)``, ``cache[i]`` / ``cache[token]``.
    Whole-split arrays for vectorised scoring: ``cache.arrays['ego_fut']`` (N, 6, 2), ``['ego_fut_mask']``, etc.
    """

    def __init__(self, arrays: Dict[str, np.ndarray], meta: Dict[str, Any], split: str):
        self.arrays = arrays
        self.meta = meta
        self.split = split
        self.tokens: List[str] = arrays["token"].tolist()
        self._index = {t: i for i, t in enumerate(self.tokens)}

    def __len__(self) -> int:
        return len(self.tokens)

    def index_of(self, token: str) -> int:
        """Position of a sample token; InputError if absent."""
        if token not in self._index:
            raise InputError(f"GT cache split {self.split!r}", "a sample token of this split",
                             f"unknown token {token!r}", "check that predictions and cache come from the same split")
        return self._index[token]

    def __getitem__(self, key: Union[int, str]) -> GTSample:
        i = self.index_of(key) if isinstance(key, str) else int(key)
        a = self.arrays
        off = a["fut_box_offsets"]
        steps = int(a["fut_steps"][i])
        fut = [(int(off[i * EGO_STEPS + t]), int(off[i * EGO_STEPS + t + 1])) for t in range(steps)]
        lo, hi = int(a["agent_offsets"][i]), int(a["agent_offsets"][i + 1])
        return GTSample(
            token=self.tokens[i], scene_token=str(a["scene_token"][i]), scene_name=str(a["scene_name"][i]),
            timestamp=int(a["timestamp"][i]), ego_fut=a["ego_fut"][i], ego_fut_mask=a["ego_fut_mask"][i],
            command=int(a["command"][i]), ego_global_xy=a["ego_global_xy"][i],
            fut_boxes=[a["fut_boxes"][s:e] for s, e in fut], fut_box_names=[a["fut_box_names"][s:e] for s, e in fut],
            fut_box_heading=[a["fut_box_heading"][s:e] for s, e in fut],
            fut_box_num_lidar_pts=[a["fut_box_num_lidar_pts"][s:e] for s, e in fut],
            fut_box_num_radar_pts=[a["fut_box_num_radar_pts"][s:e] for s, e in fut],
            fut_box_instance=[a["fut_box_instance"][s:e] for s, e in fut],
            agent_boxes=a["agent_boxes"][lo:hi], agent_names=a["agent_names"][lo:hi],
            agent_num_lidar_pts=a["agent_num_lidar_pts"][lo:hi], agent_num_radar_pts=a["agent_num_radar_pts"][lo:hi],
            agent_instance=a["agent_instance"][lo:hi], agent_visibility=a["agent_visibility"][lo:hi],
            agent_global_xy=a["agent_global_xy"][lo:hi], agent_fut=a["agent_fut"][lo:hi],
            agent_fut_mask=a["agent_fut_mask"][lo:hi], agent_fut_yaw=a["agent_fut_yaw"][lo:hi],
            ped_crossings=_lines(a, "ped_crossing", i), boundaries=_lines(a, "boundary", i),
            dividers=_lines(a, "divider", i), lidar2ego_translation=a["lidar2ego_translation"][i],
            lidar2ego_rotation=a["lidar2ego_rotation"][i], bevplanner_boundaries=_lines(a, BEV_KIND, i),
            bevplanner_map_fallback=bool(a["bevplanner_map_fallback"][i]),
        )

    def lidar2ego(self, rows: Union[Sequence[int], np.ndarray, None] = None) -> np.ndarray:
        """(R, 4, 4) float64 LIDAR_TOP -> ego transforms of samples ``rows`` (default all), for
        ``evaluate_planning(lidar2ego=...)``."""
        a = self.arrays
        rows = np.arange(len(self)) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)
        return np.stack([pose_matrix(a["lidar2ego_translation"][i], a["lidar2ego_rotation"][i]) for i in rows]
                        ) if len(rows) else np.zeros((0, 4, 4))

    def bevplanner_boundaries(self, i: int) -> List[np.ndarray]:
        """BEV-Planner's boundary polylines of sample i: float32 (20, 2) arrays, **ego** frame (m)."""
        return _lines(self.arrays, BEV_KIND, int(i))

    def map_annos(self, i: int) -> Dict[int, List[np.ndarray]]:
        """``{0: ped crossings, 1: dividers, 2: boundaries}`` of sample i (raw polylines, lidar frame, m)."""
        return {k: _lines(self.arrays, kind, int(i)) for k, kind in enumerate(MAP_CLASSES)}


# ------------------------------------------------------------------------------------------------------- writing
#: Per-box arrays stored alongside ``fut_boxes`` (record key = npz key) and their dtypes.
FUT_BOX_FIELDS: Dict[str, Any] = {"fut_box_heading": np.float64, "fut_box_num_lidar_pts": np.int64,
                                  "fut_box_num_radar_pts": np.int64, "fut_box_instance": np.int64}
#: Record key of each of :data:`MAP_CLASSES`.
RECORD_MAP_KEYS = ("ped_crossings", "dividers", "boundaries")


def pack_records(records: Sequence[Mapping[str, Any]]) -> Dict[str, np.ndarray]:
    """Per-sample GT records (from :func:`ddeval.data.infos.build_scene`, sorted by timestamp) -> npz arrays."""
    n = len(records)
    out: Dict[str, np.ndarray] = {"format_version": np.array(FORMAT_VERSION, dtype=np.int64)}
    for key in ("token", "scene_token", "scene_name"):
        out[key] = _str_array([r[key] for r in records])
    out["timestamp"] = np.array([r["timestamp"] for r in records], dtype=np.int64).reshape(n)
    out["ego_fut"] = _stack([r["ego_fut"] for r in records], (EGO_STEPS, 2), np.float64)
    out["ego_fut_mask"] = _stack([r["ego_fut_mask"] for r in records], (EGO_STEPS,), bool)
    out["command"] = np.array([r["command"] for r in records], dtype=np.int64).reshape(n)
    out["ego_global_xy"] = _stack([np.asarray(r["ego_global_xy"])[:2] for r in records], (2,), np.float64)
    out["lidar2ego_translation"] = _stack([r["lidar2ego_translation"] for r in records], (3,), np.float64)
    out["lidar2ego_rotation"] = _stack([r["lidar2ego_rotation"] for r in records], (4,), np.float64)

    step_boxes: List[np.ndarray] = []
    step_names: List[np.ndarray] = []
    step_fields: Dict[str, List[np.ndarray]] = {key: [] for key in FUT_BOX_FIELDS}
    counts = np.zeros((n, EGO_STEPS), dtype=np.int64)
    for i, r in enumerate(records):
        for t, (b, nm) in enumerate(zip(r["fut_boxes"], r["fut_box_names"])):
            step_boxes.append(np.asarray(b, dtype=np.float64).reshape(-1, 7))
            step_names.append(np.asarray(nm))
            counts[i, t] = len(step_boxes[-1])
            for key, dtype in FUT_BOX_FIELDS.items():
                step_fields[key].append(np.asarray(r[key][t], dtype=dtype).reshape(-1))
                if len(step_fields[key][-1]) != counts[i, t]:
                    raise ValueError(f"record {i} step {t}: {len(step_fields[key][-1])} {key} for "
                                     f"{counts[i, t]} boxes")
    out["fut_boxes"] = _concat(step_boxes, (7,), np.float64)
    for key, dtype in FUT_BOX_FIELDS.items():
        out[key] = _concat(step_fields[key], (), dtype)
    out["fut_box_names"] = _concat_str(step_names)
    out["fut_box_offsets"] = _offsets(counts.reshape(-1))
    out["fut_steps"] = np.array([len(r["fut_boxes"]) for r in records], dtype=np.int64).reshape(n)

    out["agent_boxes"] = _concat([np.asarray(r["agent_boxes"]).reshape(-1, 7) for r in records], (7,), np.float64)
    out["agent_names"] = _concat_str([np.asarray(r["agent_names"]).reshape(-1) for r in records])
    out["agent_num_lidar_pts"] = _concat([np.asarray(r["agent_num_lidar_pts"]).reshape(-1) for r in records], (),
                                         np.int64)
    out["agent_num_radar_pts"] = _concat([np.asarray(r["agent_num_radar_pts"]).reshape(-1) for r in records], (),
                                         np.int64)
    for key in ("agent_instance", "agent_visibility"):
        out[key] = _concat([np.asarray(r[key]).reshape(-1) for r in records], (), np.int64)
    out["agent_global_xy"] = _concat([np.asarray(r["agent_global_xy"]).reshape(-1, 2) for r in records], (2,),
                                     np.float64)
    out["agent_fut_yaw"] = _concat([np.asarray(r["agent_fut_yaw"]).reshape(-1, AGENT_STEPS) for r in records],
                                   (AGENT_STEPS,), np.float64)
    out["agent_fut"] = _concat([np.asarray(r["agent_fut"]).reshape(-1, AGENT_STEPS, 2) for r in records],
                               (AGENT_STEPS, 2), np.float64)
    out["agent_fut_mask"] = _concat([np.asarray(r["agent_fut_mask"]).reshape(-1, AGENT_STEPS) for r in records],
                                    (AGENT_STEPS,), bool)
    out["agent_offsets"] = _offsets([len(np.asarray(r["agent_boxes"]).reshape(-1, 7)) for r in records])

    for kind, key in zip(MAP_CLASSES, RECORD_MAP_KEYS):
        lines = [np.asarray(line, dtype=np.float64).reshape(-1, 2) for r in records for line in r[key]]
        out[f"{kind}_points"] = _concat(lines, (2,), np.float64)
        out[f"{kind}_point_offsets"] = _offsets([len(line) for line in lines])
        out[f"{kind}_line_offsets"] = _offsets([len(r[key]) for r in records])
    lines = [np.asarray(line, dtype=np.float32).reshape(-1, 2) for r in records for line in r["bevplanner_boundaries"]]
    out[f"{BEV_KIND}_points"] = _concat(lines, (2,), np.float32)
    out[f"{BEV_KIND}_point_offsets"] = _offsets([len(line) for line in lines])
    out[f"{BEV_KIND}_line_offsets"] = _offsets([len(r["bevplanner_boundaries"]) for r in records])
    out["bevplanner_map_fallback"] = np.array([bool(r["bevplanner_map_fallback"]) for r in records],
                                              dtype=bool).reshape(n)
    return out


#: zlib level of the npz members: 1 writes twice as fast as ``np.savez_compressed``'s 6 for ~6 % more bytes.
NPZ_COMPRESSLEVEL = 1


def write_npz(path: Union[str, Path], arrays: Mapping[str, np.ndarray]) -> str:
    """Write arrays as a compressed npz at ``path`` via a temporary file and rename; returns its SHA-256.

    The file is what ``np.savez_compressed`` writes (a deflated zip of ``<key>.npy`` members, no pickles), at zlib
    level :data:`NPZ_COMPRESSLEVEL`; ``np.load`` reads it the same way."""
    data = npz_bytes(arrays)
    atomic_write(path, lambda f: f.write(data), overwrite=True)
    return hashlib.sha256(data).hexdigest()


def npz_bytes(arrays: Mapping[str, np.ndarray], level: int = NPZ_COMPRESSLEVEL) -> bytes:
    """The bytes of a compressed npz of ``arrays`` (members ``<key>.npy``, ``allow_pickle=False``)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=level, allowZip64=True) as zf:
        for key, value in arrays.items():
            with zf.open(f"{key}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)
    return buf.getvalue()


def index_json(splits: Mapping[str, Mapping[str, Any]], source: Mapping[str, Any]) -> Dict[str, Any]:
    """The index document: format, version, frame, per split {file, samples, sha256}, and the source dataset."""
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "frame": FRAME, "ego_steps": EGO_STEPS,
            "agent_steps": AGENT_STEPS, "dt_s": DT_S, "commands": list(COMMANDS),
            "splits": {k: dict(v) for k, v in splits.items()}, "source": dict(source)}


# ------------------------------------------------------------------------------------------------------- reading
def load_gt_cache(path_or_dir: Union[str, Path], split: str = "val", verify: bool = True) -> GTCache:
    """Load one split of a GT cache.

    Args:
        path_or_dir: the ``create-data`` output folder, its ``gt_cache`` folder, ``gt_cache/index.json``, or a
            ``<split>.npz`` file directly (then only the npz's own format_version is checked).
        split: "val" or "train" (ignored when an npz file is given).
        verify: check the npz's SHA-256 against the index.

    Returns:
        A :class:`GTCache`. Raises :class:`InputError` naming the file when it is missing, of another format or
        version, or damaged.
    """
    path = Path(path_or_dir)
    if path.is_file() and path.suffix == ".npz":
        arrays = _read_npz(path)
        return GTCache(arrays, {"format": FORMAT, "format_version": FORMAT_VERSION, "file": str(path)},
                       path.stem)
    index_path = path if path.is_file() else (path / INDEX_NAME if (path / INDEX_NAME).is_file()
                                              else path / "gt_cache" / INDEX_NAME)
    if not index_path.is_file():
        raise InputError("GT cache", f"a folder with gt_cache/{INDEX_NAME} (written by `ddeval create-data`)",
                         f"nothing at {path}" if not path.exists() else f"no {INDEX_NAME} under {path}",
                         "run `ddeval create-data --dataroot D --version V --out DIR` and pass DIR")
    meta = read_json(index_path, "GT cache index", _FIX, expect=dict)
    _check_version(meta, index_path)
    splits = meta.get("splits", {})
    if not isinstance(splits, dict) or not all(isinstance(v, dict) and isinstance(v.get("file"), str)
                                               for v in splits.values()):
        raise InputError(f"GT cache {index_path}", "'splits' as {name: {'file': ..., 'samples': ..., 'sha256': ...}}",
                         f"{type(splits).__name__} {str(splits)[:80]}", _FIX)
    if split not in splits:
        raise InputError(f"GT cache {index_path}", f"a split {split!r}", f"splits {sorted(splits)}",
                         "pass one of those as split")
    npz_path = index_path.parent / splits[split]["file"]
    if not npz_path.is_file():
        raise InputError(f"GT cache split {split!r}", "its npz file", f"no file at {npz_path}", _FIX)
    if verify and splits[split].get("sha256"):
        digest = sha256_file(npz_path)
        if digest != splits[split]["sha256"]:
            raise InputError(f"GT cache file {npz_path}", f"SHA-256 {splits[split]['sha256'][:12]}… (from the index)",
                             f"{digest[:12]}… (the file changed or is damaged)", _FIX)
    arrays = _read_npz(npz_path)
    if len(arrays["token"]) != splits[split].get("samples", len(arrays["token"])):
        raise InputError(f"GT cache file {npz_path}", f"{splits[split]['samples']} samples (index)",
                         f"{len(arrays['token'])}", _FIX)
    return GTCache(arrays, meta, split)


REQUIRED_KEYS = ("format_version", "token", "scene_token", "scene_name", "timestamp", "ego_fut", "ego_fut_mask",
                 "command", "ego_global_xy", "fut_boxes", "fut_box_names", "fut_box_offsets", "fut_steps",
                 "fut_box_heading", "fut_box_num_lidar_pts", "fut_box_num_radar_pts", "fut_box_instance",
                 "agent_boxes", "agent_names", "agent_num_lidar_pts", "agent_num_radar_pts", "agent_instance",
                 "agent_visibility", "agent_global_xy",
                 "agent_fut", "agent_fut_mask", "agent_fut_yaw", "agent_offsets", "lidar2ego_translation",
                 "lidar2ego_rotation", "bevplanner_map_fallback") + tuple(
    f"{k}_{s}" for k in MAP_CLASSES + (BEV_KIND,) for s in ("points", "point_offsets", "line_offsets"))


def _read_npz(path: Path) -> Dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as exc:
        raise InputError(f"GT cache file {path}", "an npz written by `ddeval create-data`",
                         f"unreadable ({type(exc).__name__}: {exc})", _FIX) from None
    if "format_version" in arrays:  # an older cache is refused by version first (clearer than missing arrays)
        _check_version({"format": FORMAT, "format_version": int(arrays["format_version"])}, path)
    missing = [k for k in REQUIRED_KEYS if k not in arrays]
    if missing:
        raise InputError(f"GT cache file {path}", f"arrays {list(REQUIRED_KEYS)}", f"missing {missing}", _FIX)
    return arrays


def _check_version(meta: Mapping[str, Any], where: Path) -> None:
    if meta.get("format") != FORMAT:
        raise InputError(f"GT cache {where}", f"format {FORMAT!r}", f"{meta.get('format')!r}", _FIX)
    if meta.get("format_version") != FORMAT_VERSION:
        raise InputError(f"GT cache {where}", f"format_version {FORMAT_VERSION}",
                         f"{meta.get('format_version')!r}",
                         "re-create it with this ddeval (`ddeval create-data --overwrite`) or use the ddeval "
                         "version that wrote it")


def _lines(a: Mapping[str, np.ndarray], kind: str, i: int) -> List[np.ndarray]:
    lo, hi = int(a[f"{kind}_line_offsets"][i]), int(a[f"{kind}_line_offsets"][i + 1])
    po = a[f"{kind}_point_offsets"]
    pts = a[f"{kind}_points"]
    return [pts[po[j]:po[j + 1]] for j in range(lo, hi)]


def _offsets(counts: Sequence[int]) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(np.asarray(counts, dtype=np.int64))]).astype(np.int64)


def _str_array(items: List[str]) -> np.ndarray:
    return np.array(items, dtype=str) if items else np.zeros((0,), dtype="<U1")


def _concat_str(parts: List[np.ndarray]) -> np.ndarray:
    """The strings of several 1-D arrays as one, with the dtype :func:`_str_array` gives the same strings (``<U``
    of the longest, ``<U1`` when empty), without a Python list of millions of strings in between."""
    parts = [p.astype(str) if p.dtype.kind != "U" else p for p in parts if len(p)]
    if not parts:
        return np.zeros((0,), dtype="<U1")
    out = np.concatenate(parts)
    width = max(1, int(np.char.str_len(out).max()))
    return out.astype(f"<U{width}", copy=False)


def _stack(items: List[Any], shape: tuple, dtype) -> np.ndarray:
    return np.stack([np.asarray(x, dtype=dtype) for x in items]) if items else np.zeros((0,) + shape, dtype=dtype)


def _concat(items: List[np.ndarray], shape: tuple, dtype) -> np.ndarray:
    items = [np.asarray(x, dtype=dtype) for x in items]
    return np.concatenate(items).astype(dtype) if items else np.zeros((0,) + shape, dtype=dtype)
