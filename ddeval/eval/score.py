"""`ddeval score`: a predictions file + the GT cache -> L2 / collision tables under every protocol, their breakdown
per command and moving / stationary, and detection / map / motion metrics where the predictions carry them.

Scoring never builds the training pipeline and never runs a model: it reads the predictions file and the GT cache
that `ddeval create-data` wrote. Map AP (SparseDrive's Chamfer AP) and the motion metrics (SparseDrive's minADE /
minFDE / MR / EPA) read their GT from the cache; detection (mAP / NDS) runs the devkit's ``DetectionEval`` and so
needs the nuScenes tables: the dataroot / version recorded in the cache index (``source``), or ``--dataroot``.
Each part is scored over the samples that carry it; planning only when the file's tasks include it (a
perception-only file, ``meta.tasks`` = ["detection", "map"], gets no planning tables). Every number is computed
under a named protocol card, recorded in metrics.json.
"""
from __future__ import annotations

import argparse
import os
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from ddeval.data.gt_cache import EGO_STEPS, GTCache, load_gt_cache
from ddeval.errors import InputError, OutputExistsError
from ddeval.fileio import atomic_write_json, atomic_write_text
from ddeval.eval.predictions import Predictions, load_predictions
from ddeval.metrics.map_ap import evaluate_map, map_predictions_from
from ddeval.metrics.motion import evaluate_motion, motion_gt_from_cache, motion_predictions_from
from ddeval.metrics.planning import PROTOCOLS, PlanningResult, evaluate_planning
from ddeval.metrics.protocols import PlanningProtocol, get_protocol, seen_instances, select_obstacles

METRICS_SCHEMA = "ddeval.metrics"
METRICS_VERSION = 1
HALF_SECONDS = tuple(f"{0.5 * k:.1f}s" for k in range(1, EGO_STEPS + 1))


# ------------------------------------------------------------------------------------------- obstacles per protocol
def _step_rows(cache: GTCache, i: int) -> List[slice]:
    """Rows of the cache's ``fut_box*`` arrays of each of the 6 future steps of sample i (empty past the scene
    end)."""
    off = cache.arrays["fut_box_offsets"]
    return [slice(int(off[i * EGO_STEPS + t]), int(off[i * EGO_STEPS + t + 1])) for t in range(EGO_STEPS)]


def _step_boxes(cache: GTCache, i: int, exact_heading: bool = False) -> List[tuple]:
    """(boxes (M, 7), names (M,)) of each of the 6 future steps of sample i: every annotation (GT cache v4),
    before any protocol's selection; empty past the scene end.

    ``exact_heading``: the yaw column is the cache's exact lidar-frame heading (``fut_box_heading``) instead of
    SparseDrive's yaw.
    """
    a = cache.arrays
    out = []
    for rows in _step_rows(cache, i):
        boxes = a["fut_boxes"][rows]
        if exact_heading:
            boxes = boxes.copy()
            boxes[:, 6] = a["fut_box_heading"][rows]
        out.append((boxes, a["fut_box_names"][rows]))
    return out


def seen_in_past(cache: GTCache, i: int, protocol: "str | PlanningProtocol") -> np.ndarray:
    """Instance ids that ``protocol``'s history rule admits for sample i (``stp3``): those of the vehicle / human
    annotations with visibility bin > 1 in sample i's keyframe and its ``min_past_frames`` earlier keyframes of the
    same scene (fewer at the start of a scene; such samples are dropped by ``min_past_frames`` anyway)."""
    card = get_protocol(protocol)
    a = cache.arrays
    scene = a["scene_token"][i]
    first = i
    while first > max(0, i - card.min_past_frames) and a["scene_token"][first - 1] == scene:
        first -= 1
    lo, hi = int(a["agent_offsets"][first]), int(a["agent_offsets"][i + 1])
    return seen_instances(card, a["agent_names"][lo:hi], a["agent_instance"][lo:hi], a["agent_visibility"][lo:hi])


def _agents_moved(cache: GTCache, i: int, keep: np.ndarray) -> List[np.ndarray]:
    """VAD's obstacles: the current agents `keep` moved along their GT futures (step t where the mask is 1).

    Returns 6 (M_t, 7) arrays (lidar frame): centre and yaw at step t are the GT future centre and the GT future
    yaw (``agent_fut_yaw``, the future annotation's heading in this lidar frame), size and z the current box's.
    """
    a = cache.arrays
    lo, hi = int(a["agent_offsets"][i]), int(a["agent_offsets"][i + 1])
    boxes, fut, mask = a["agent_boxes"][lo:hi][keep], a["agent_fut"][lo:hi][keep], a["agent_fut_mask"][lo:hi][keep]
    yaw = a["agent_fut_yaw"][lo:hi][keep]
    out = []
    for t in range(EGO_STEPS):
        on = mask[:, t] > 0
        moved = boxes[on].copy()
        moved[:, :2], moved[:, 6] = fut[on, t], yaw[on, t]
        out.append(moved)
    return out


def obstacles(cache: GTCache, protocol: str) -> List[List[np.ndarray]]:
    """N lists of 6 (M, 7) obstacle arrays for `protocol`, from the cache (lidar frame of each sample).

    The cache holds every future annotation with its lidar / radar point counts and instance; the card's rules
    (:func:`ddeval.metrics.protocols.select_obstacles`: classes, ``obstacle_points``, ``obstacle_history``) pick
    the obstacles. ``vad`` uses the current agents moved along their GT futures instead.

    BEV-Planner's boxes take the exact lidar-frame heading (``fut_box_heading``): it moves them global -> ego
    with full quaternions, which the per-sample lidar -> ego map of that heading reproduces exactly.
    """
    card = get_protocol(protocol)
    exact_heading = card.ego_frame
    a = cache.arrays
    out = []
    for i in range(len(cache)):
        if card.obstacles == "vad_current_agents":
            lo, hi = int(a["agent_offsets"][i]), int(a["agent_offsets"][i + 1])
            keep = select_obstacles(card, a["agent_boxes"][lo:hi], a["agent_names"][lo:hi],
                                    a["agent_num_lidar_pts"][lo:hi], a["agent_num_radar_pts"][lo:hi])
            out.append(_agents_moved(cache, i, keep))
            continue
        rows = _step_rows(cache, i)
        every = slice(rows[0].start, rows[-1].stop)  # the sample's 6 steps are consecutive rows
        seen = seen_in_past(cache, i, card) if card.obstacle_history == "seen" else None
        keep = select_obstacles(card, a["fut_boxes"][every], a["fut_box_names"][every],
                                a["fut_box_num_lidar_pts"][every], a["fut_box_num_radar_pts"][every],
                                a["fut_box_instance"][every], seen)
        out.append([boxes[keep[r.start - every.start:r.stop - every.start]].reshape(-1, 7)
                    for (boxes, _), r in zip(_step_boxes(cache, i, exact_heading), rows)])
    return out


# ------------------------------------------------------------------------------------------------------ scoring
def past_frames(cache: GTCache) -> np.ndarray:
    """(N,) number of earlier keyframes of the same scene before each cache sample (cache order is time order)."""
    scenes = cache.arrays["scene_token"]
    out = np.zeros(len(scenes), dtype=np.int64)
    for i in range(1, len(scenes)):
        out[i] = out[i - 1] + 1 if scenes[i] == scenes[i - 1] else 0
    return out


def score_planning(preds: Predictions, cache: GTCache, protocols: Sequence[str]) -> Dict[str, PlanningResult]:
    """Evaluate the predicted plans of the cache's samples (in cache order) under each protocol.

    A protocol's `min_past_frames` (ST-P3: 2) drops the samples with fewer earlier keyframes in their scene
    before evaluation, as the reference's dataset does. ``bevplanner`` gets each sample's LIDAR_TOP calibration and
    BEV-Planner's own road boundaries (ego frame) from the cache.
    """
    tokens = np.array([t for t in cache.tokens if t in preds.results], dtype=object)
    index = np.array([cache.index_of(t) for t in tokens], dtype=np.int64)
    plans = preds.plans(list(tokens)).astype(np.float32).reshape(-1, EGO_STEPS, 2)
    past = past_frames(cache)[index]
    results = {}
    for name in protocols:
        card = get_protocol(name)
        keep = past >= card.min_past_frames
        rows = index[keep]
        boxes = obstacles(cache, name)
        results[name] = evaluate_planning(
            plans[keep], cache.arrays["ego_fut"][rows].astype(np.float32),
            cache.arrays["ego_fut_mask"][rows].astype(np.float32), [boxes[i] for i in rows], protocol=name,
            tokens=list(tokens[keep]), commands=cache.arrays["command"][rows], **_frame_args(cache, card, rows))
    return results


def _frame_args(cache: GTCache, card: PlanningProtocol, rows: np.ndarray) -> Dict[str, Any]:
    """BEV-Planner's extra inputs: each sample's LIDAR_TOP calibration and its own ego-frame road boundaries."""
    if not card.ego_frame:
        return {}
    return {"lidar2ego": cache.lidar2ego(rows), "boundaries_frame": "ego",
            "boundaries": [cache.bevplanner_boundaries(int(i)) for i in rows]}


def _part_tokens(preds: Predictions, cache: GTCache, has: str) -> List[str]:
    """Cache tokens (cache order) whose prediction carries the optional part ``has`` (a SamplePrediction field)."""
    return [t for t in cache.tokens if t in preds.results and getattr(preds.results[t], has) is not None]


def score_map(preds: Predictions, cache: GTCache) -> Optional[Dict[str, Any]]:
    """SparseDrive's map AP over the samples with a ``map`` prediction; GT = the cache's raw map polylines."""
    tokens = _part_tokens(preds, cache, "map_labels")
    if not tokens:
        return None
    gt = {t: cache.map_annos(cache.index_of(t)) for t in tokens}
    return evaluate_map(map_predictions_from(preds), gt, sample_tokens=tokens)


def score_motion(preds: Predictions, cache: GTCache) -> Optional[Dict[str, Any]]:
    """SparseDrive's motion metrics over the samples with a ``motion`` prediction; GT and ego positions from the
    cache (global frame for matching and range, lidar frame for the trajectories)."""
    tokens = _part_tokens(preds, cache, "motion_trajectories")
    if not tokens:
        return None
    rows = [cache.index_of(t) for t in tokens]
    gt = motion_gt_from_cache(cache, rows)
    return evaluate_motion(gt, motion_predictions_from(preds, tokens), cache.arrays["ego_global_xy"][rows])


def _devkit(cache: GTCache, dataroot: Optional[str]) -> Any:
    """The devkit ``NuScenes`` of the cache's source dataset (or of ``dataroot``), for detection scoring."""
    source = cache.meta.get("source", {})
    root = dataroot or source.get("dataroot")
    version = source.get("version", "v1.0-mini" if dataroot is None else None)
    if version is None:
        version = "v1.0-trainval" if os.path.isdir(os.path.join(dataroot, "v1.0-trainval")) else "v1.0-mini"
    if not root or not os.path.isdir(os.path.join(root, version)):
        raise InputError("detection scoring", f"the nuScenes dataroot with {version}/ (the devkit's DetectionEval "
                         "reads its tables)", f"nothing at {os.path.join(root or '?', version)}",
                         "pass --dataroot DIR (the dataset `ddeval create-data` converted)")
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version=version, dataroot=root, verbose=False)


def score_detection(preds: Predictions, cache: GTCache, dataroot: Optional[str] = None) -> Optional[Dict[str, Any]]:
    """nuScenes mAP / NDS (devkit ``DetectionEval``) over the samples with a ``detection`` prediction."""
    tokens = _part_tokens(preds, cache, "detection")
    if not tokens:
        return None
    from ddeval.metrics.detection import evaluate_detection  # imports the devkit's DetectionEval

    nusc = _devkit(cache, dataroot)
    return evaluate_detection(nusc, {t: preds.results[t].detection for t in tokens}, sample_tokens=tokens)


def half_second_columns(result: PlanningResult, key: str) -> List[float]:
    """The protocol's own convention at 0.5 s ... 3.0 s; the 1/2/3 s values are the reference-exact ones."""
    native = result.table()[key]
    convention = result.protocol.col_convention if key != "L2" else result.protocol.l2_convention
    values = result.per_step[key]
    cols = []
    for k in range(1, EGO_STEPS + 1):
        if k % 2 == 0:
            cols.append(native[k // 2 - 1])
        elif convention == "at_t":
            cols.append(float(values[k - 1]))
        elif convention == "any_up_to_t" and key in result.flags and len(result.flags[key]):
            cols.append(float(result.flags[key][:, :k].any(1).mean()))
        else:
            cols.append(float(np.mean(values[:k])))
    return cols + [native[3]]


def format_table(result: PlanningResult) -> str:
    """Paper-style Markdown table: rows L2 (m) and collision (%), columns 0.5 s ... 3.0 s and avg."""
    card = result.protocol
    col_key = card.reported_col_key
    header = f"protocol {card.name} v{card.version} ({card.l2_convention}; {result.num_samples} samples, " \
             f"{result.num_skipped} skipped) - {card.reference}"
    rows = ["| metric | " + " | ".join(HALF_SECONDS) + " | avg |", "|---" * (EGO_STEPS + 2) + "|"]
    rows.append("| L2 (m) | " + " | ".join(f"{v:.3f}" for v in half_second_columns(result, "L2")) + " |")
    rows.append(f"| Col. (%) [{col_key}] | " + " | ".join(f"{100 * v:.3f}" for v in
                                                       half_second_columns(result, col_key)) + " |")
    if "obj_col" in result.per_step and col_key != "obj_col":
        rows.append("| GT col. (%) [obj_col] | " + " | ".join(f"{100 * v:.3f}" for v in
                                                           half_second_columns(result, "obj_col")) + " |")
    return header + "\n" + "\n".join(rows)


def _fmt(value: float, scale: float = 1.0) -> str:
    return "n/a" if value is None or not np.isfinite(value) else f"{scale * value:.3f}"


def format_breakdown(result: PlanningResult) -> str:
    """Markdown table of the protocol's native 1 / 2 / 3 s / avg values per command and moving / stationary."""
    col_key = result.protocol.reported_col_key
    rows = [f"breakdown ({result.protocol.name}): L2 (m) and Col. (%) [{col_key}] at 1 / 2 / 3 s and avg",
            "| group | samples | L2 1s | L2 2s | L2 3s | L2 avg | Col 1s | Col 2s | Col 3s | Col avg |",
            "|---" * 10 + "|"]
    for name, entry in result.breakdown.items():
        table = entry["table"]
        cells = [_fmt(v) for v in table["L2"]] + [_fmt(v, 100.0) for v in table.get(col_key, [None] * 4)]
        rows.append(f"| {name} | {entry['num_samples']} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def format_perception(doc: Dict[str, Any]) -> List[str]:
    """One line per scored perception part (detection, map, motion), naming its protocol and sample count."""
    lines = []
    det = doc.get("detection")
    if det:
        aps = ", ".join(f"{k} {v:.3f}" for k, v in det.get("mean_dist_aps", {}).items())
        lines.append(f"detection ({det['protocol']['name']} {det['protocol']['config']}, "
                     f"{det['protocol']['num_samples']} samples): mAP {det['mAP']:.4f} NDS {det['NDS']:.4f}"
                     + (f" ({aps})" if aps else ""))
    mp = doc.get("map")
    if mp:
        lines.append(f"map ({mp['protocol']['name']}, {mp['protocol']['num_samples']} samples): mAP {mp['mAP']:.4f} "
                     + " ".join(f"{c} {mp[c]:.4f}" for c in mp["protocol"]["classes"]))
    mo = doc.get("motion")
    if mo:
        for cls in mo["protocol"]["classes"]:
            r = mo[cls]
            lines.append(f"motion ({mo['protocol']['name']}, {mo['protocol']['num_samples']} samples) {cls}: "
                         f"minADE {_fmt(r['min_ade_err'])} minFDE {_fmt(r['min_fde_err'])} "
                         f"MR {_fmt(r['miss_rate_err'])} EPA {_fmt(r['EPA'])} ({r['num_gts']} GT)")
    return lines


def metrics_document(pred_path: str, preds: Predictions, cache: GTCache, gt_dir: str,
                     planning: Dict[str, PlanningResult], extra: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
    """metrics.json; its ``data`` block (dataset, synthetic seed, version, split, samples: ``ddeval.eval.data_ref``)
    is what `ddeval compare` ranks rows within."""
    from ddeval.eval.data_ref import data_block

    scored = len([t for t in cache.tokens if t in preds.results])
    doc = {"schema": METRICS_SCHEMA, "schema_version": METRICS_VERSION, "predictions": os.path.abspath(pred_path),
           "model": preds.meta.get("model"), "inputs": preds.meta.get("inputs"), "tasks": preds.tasks,
           "meta": preds.meta,
           "data": data_block(cache.meta.get("source") or {}, cache.split, len(cache), scored),
           "gt": {"dir": os.path.abspath(gt_dir), "split": cache.split, "samples": len(cache), "scored": scored},
           "planning": {name: r.to_dict() for name, r in planning.items()}}
    doc.update(extra or {})
    return doc


def _write_csv(path: str, result: PlanningResult) -> None:
    atomic_write_text(path, result.per_sample.to_csv(index=False))


def score(pred_path: str, gt_dir: str, protocols: Sequence[str] = ("all",), out_dir: Optional[str] = None,
          split: str = "val", allow_missing: bool = False, overwrite: bool = False,
          dataroot: Optional[str] = None) -> Dict[str, Any]:
    """Score a predictions file; print nothing, return the metrics document (and write it to `out_dir`).

    ``dataroot`` overrides the nuScenes folder the cache index records (only detection scoring reads it).
    """
    names = list(PROTOCOLS) if "all" in protocols else list(protocols)
    for name in names:
        get_protocol(name)
    if out_dir and os.path.exists(os.path.join(out_dir, "metrics.json")) and not overwrite:
        raise OutputExistsError(os.path.join(out_dir, "metrics.json"))
    cache = load_gt_cache(gt_dir, split)
    preds = load_predictions(pred_path, expected_tokens=cache.tokens, allow_missing=allow_missing)
    if not any(t in preds.results for t in cache.tokens):
        raise InputError(pred_path, f"predictions for the {split} samples of {gt_dir}", "none of them",
                         "score the split the predictions were made for (--split)")
    planning = score_planning(preds, cache, names) if "planning" in preds.tasks else {}
    parts = {"detection": score_detection(preds, cache, dataroot), "map": score_map(preds, cache),
             "motion": score_motion(preds, cache)}
    doc = metrics_document(pred_path, preds, cache, gt_dir, planning, {k: v for k, v in parts.items() if v})
    doc["gt"]["scored_parts"] = {k: (v["protocol"]["num_samples"] if v else 0) for k, v in parts.items()}
    doc["gt"]["missing"] = len(preds.missing)
    doc["tables"] = {name: format_table(r) for name, r in planning.items()}
    doc["breakdown_tables"] = {name: format_breakdown(r) for name, r in planning.items()}
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
        for name, r in planning.items():
            _write_csv(os.path.join(out_dir, f"per_sample_{name}.csv"), r)
        atomic_write_json(os.path.join(out_dir, "metrics.json"), doc, indent=2, default=float)
    return doc


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pred", required=True, help="predictions file (JSON, see docs/predictions.md)")
    p.add_argument("--gt", required=True, help="the folder `ddeval create-data` wrote (holds gt_cache/)")
    p.add_argument("--protocol", default="all", choices=["all", *PROTOCOLS],
                   help="planning protocol (see docs/conventions.md)")
    p.add_argument("--split", default="val", help="GT cache split the predictions are for")
    p.add_argument("--out", default=None, help="folder for metrics.json and per-sample CSVs")
    p.add_argument("--allow-missing", action="store_true", help="score the samples present, report the missing")
    p.add_argument("--overwrite", action="store_true", help="replace an existing metrics.json in --out")
    p.add_argument("--dataroot", default=None,
                   help="nuScenes folder for detection scoring (default: the one the GT cache index records)")


def run(args: argparse.Namespace) -> int:
    doc = score(args.pred, args.gt, [args.protocol], args.out, args.split, args.allow_missing, args.overwrite,
                args.dataroot)
    print(f"model {doc['model']}: {doc['gt']['scored']} of {doc['gt']['samples']} {doc['gt']['split']} samples"
          + ("" if doc["planning"] else " (no planning in the file's tasks)"))
    for name, table in doc["tables"].items():
        print("\n" + table)
        print("\n" + doc["breakdown_tables"][name])
    lines = format_perception(doc)
    if lines:
        print("\n" + "\n".join(lines))
    if args.out:
        print(f"\nwrote {os.path.join(args.out, 'metrics.json')}")
    return 0
