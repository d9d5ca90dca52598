"""`ddeval score`: a predictions file + the GT cache -> L2 / collision tables under every protocol, their breakdown
per command and moving / stationary, and detection / map / motion metrics where the predictions carry them.

Scoring never builds the training pipeline and never runs a model: it reads the predictions file and the GT cache
that `ddeval create-data` wrote. Map AP (SparseDrive's Chamfer AP) and the motion metrics (SparseDrive's minADE /
minFDE / MR / EPA) read their GT from the cache; detection (mAP / NDS) runs the devkit's ``DetectionEval`` and so
needs the nuScenes tables: the dataroot / version recorded in the cache index (``source``), or ``--dataroot``.
Each part is scored over the samples that carry it; planning only when the file's tasks include it (a
perception-only file, ``meta.tasks`` = ["detection", "map"], gets no planning tables). Plans with ``candidates``
also get the ``multimode`` block (min-over-K L2 per protocol, mode diversity D: ``ddeval.eval.multimode``). Every
number is computed under a named protocol card, recorded in metrics.json.
"""
from __future__ import annotations

import argparse
import os
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from ddeval.data.gt_cache import EGO_STEPS, GTCache, load_gt_cache
from ddeval.errors import InputError, OutputExistsError
from ddeval.argtypes import check_output_folder, non_negative_int
from ddeval.fileio import atomic_write_json, atomic_write_text, staged_folder
from ddeval.eval.bootstrap import (DEFAULT_RESAMPLES, DEFAULT_SEED, format_events, method_block, planning_events,
                                   protocol_intervals)
from ddeval.eval.data_ref import data_block, perception_track
from ddeval.eval.intervals_table import format_intervals
from ddeval.eval.multimode import format_multimode, score_multimode
from ddeval.eval.predictions import Predictions, load_predictions
from ddeval.eval.seeds import apply_seed_means, check_one_run, format_seeds, seed_block
from ddeval.metrics.map_ap import evaluate_map, map_predictions_from
from ddeval.metrics.motion import evaluate_motion, motion_gt_from_cache, motion_predictions_from
from ddeval.metrics.planning import PROTOCOLS, PlanningResult, evaluate_planning
from ddeval.metrics.obstacles import cache_obstacles, history_keep, obstacle_lists, past_frames
from ddeval.metrics.protocols import PlanningProtocol, get_protocol

METRICS_SCHEMA = "ddeval.metrics"
METRICS_VERSION = 1
HALF_SECONDS = tuple(f"{0.5 * k:.1f}s" for k in range(1, EGO_STEPS + 1))


# ------------------------------------------------------------------------------------------------------ scoring
def obstacles(cache: GTCache, protocol: "str | PlanningProtocol") -> List[List[np.ndarray]]:
    """N lists of 6 (M, 7) obstacle arrays for `protocol`, from the cache (lidar frame of each sample); see
    :func:`ddeval.metrics.obstacles.cache_obstacles`."""
    return obstacle_lists(cache, get_protocol(protocol))


def scored_tokens(preds: Predictions, cache: GTCache) -> List[str]:
    """The cache tokens (cache order) that have a prediction: the samples ``ddeval score`` scores."""
    return [t for t in cache.tokens if t in preds.results]


def score_planning(preds: Predictions, cache: GTCache, cards: Sequence[PlanningProtocol],
                   scored: Optional[Sequence[str]] = None) -> Dict[str, PlanningResult]:
    """Evaluate the predicted plans of the cache's samples (in cache order) under each protocol card.

    A card's `min_past_frames` (ST-P3: 2) drops the samples with fewer earlier keyframes in their scene
    before evaluation, as the reference's dataset does. Ego-frame cards (``bevplanner``) get each sample's LIDAR_TOP
    calibration and BEV-Planner's own road boundaries (ego frame) from the cache. Each result's per-sample frame
    also carries the sample's ``scene_token`` (the bootstrap's unit). ``scored``: :func:`scored_tokens`, if known.
    """
    tokens = np.array(scored_tokens(preds, cache) if scored is None else list(scored), dtype=object)
    index = np.array([cache.index_of(t) for t in tokens], dtype=np.int64)
    plans = preds.plans(list(tokens)).astype(np.float32).reshape(-1, EGO_STEPS, 2)
    past = past_frames(cache)[index]
    results = {}
    for card in cards:
        keep = history_keep(card, past)
        rows = index[keep]
        result = evaluate_planning(
            plans[keep], cache.arrays["ego_fut"][rows].astype(np.float32),
            cache.arrays["ego_fut_mask"][rows].astype(np.float32), cache_obstacles(cache, card).take(rows),
            protocol=card, tokens=list(tokens[keep]), commands=cache.arrays["command"][rows],
            **_frame_args(cache, card, rows))
        result.per_sample.insert(2, "scene_token", [str(x) for x in cache.arrays["scene_token"][rows]])
        results[card.name] = result
    return results


def planning_intervals(planning: Dict[str, PlanningResult], resamples: int, seed: int) -> Dict[str, Any]:
    """{protocol: :func:`ddeval.eval.bootstrap.protocol_intervals`} (empty with ``resamples`` 0)."""
    if resamples <= 0:
        return {}
    return {name: protocol_intervals(r.protocol, r.per_sample, resamples, seed) for name, r in planning.items()
            if r.num_samples > 0}


def _frame_args(cache: GTCache, card: PlanningProtocol, rows: np.ndarray) -> Dict[str, Any]:
    """Ego-frame cards' extra inputs: each sample's LIDAR_TOP calibration and its own ego-frame road boundaries."""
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
                     planning: Dict[str, PlanningResult], extra: Optional[Dict[str, Any]] = None,
                     scored: Optional[int] = None) -> Dict[str, Any]:
    """metrics.json; its ``data`` block (dataset, synthetic seed, version, split, samples: ``ddeval.eval.data_ref``)
    is what `ddeval compare` ranks rows within. ``scored``: the number of scored samples, if known."""
    scored = len(scored_tokens(preds, cache)) if scored is None else scored
    doc = {"schema": METRICS_SCHEMA, "schema_version": METRICS_VERSION, "predictions": os.path.abspath(pred_path),
           "model": preds.meta.get("model"), "inputs": preds.meta.get("inputs"), "tasks": preds.tasks,
           "meta": preds.meta,
           "data": data_block(cache.meta.get("source") or {}, cache.split, len(cache), scored,
                              perception_track(preds.meta.get("inputs"))),
           "gt": {"dir": os.path.abspath(gt_dir), "split": cache.split, "samples": len(cache), "scored": scored},
           "planning": {name: r.to_dict() for name, r in planning.items()}}
    doc.update(extra or {})
    return doc


def _score_file(pred_path: str, cache: GTCache, gt_dir: str, cards: Sequence[PlanningProtocol],
                allow_missing: bool, dataroot: Optional[str], bootstrap: int, bootstrap_seed: int
                ) -> Tuple[Dict[str, Any], Dict[str, PlanningResult], Any]:
    """One predictions file scored: (metrics document, planning results, per-mode frame or None)."""
    preds = load_predictions(pred_path, expected_tokens=cache.tokens, allow_missing=allow_missing)
    scored = scored_tokens(preds, cache)
    if not scored:
        raise InputError(pred_path, f"predictions for the {cache.split} samples of {gt_dir}", "none of them",
                         "score the split the predictions were made for (--split)")
    planning = score_planning(preds, cache, cards, scored) if "planning" in preds.tasks else {}
    parts = {"detection": score_detection(preds, cache, dataroot), "map": score_map(preds, cache),
             "motion": score_motion(preds, cache)}
    multimode = score_multimode(preds, cache, cards) if "planning" in preds.tasks else None
    per_mode = multimode.pop("per_sample") if multimode else None
    extra = {k: v for k, v in parts.items() if v}
    doc = metrics_document(pred_path, preds, cache, gt_dir, planning,
                           dict(extra, multimode=multimode) if multimode else extra, len(scored))
    intervals = planning_intervals(planning, bootstrap, bootstrap_seed)
    doc["bootstrap"] = method_block(bootstrap, bootstrap_seed) if intervals else {"method": "off", "resamples": 0}
    for name, entry in intervals.items():
        doc["planning"][name]["intervals"] = entry
    for name, r in planning.items():  # the counts behind each collision rate, bootstrap on or off
        doc["planning"][name]["events"] = planning_events(r.protocol, r.per_sample)
    doc["gt"]["scored_parts"] = {k: (v["protocol"]["num_samples"] if v else 0) for k, v in parts.items()}
    doc["gt"]["missing"] = len(preds.missing)
    doc["tables"] = {name: "\n".join(filter(None, [format_table(r), format_events(doc["planning"][name]["events"])]))
                     for name, r in planning.items()}
    doc["breakdown_tables"] = {name: format_breakdown(r) for name, r in planning.items()}
    doc["interval_tables"] = {name: format_intervals(r, intervals[name], doc["bootstrap"])
                              for name, r in planning.items() if name in intervals}
    return doc, planning, per_mode


def _score_seeds(paths: Sequence[str], cache: GTCache, gt_dir: str, cards: Sequence[PlanningProtocol],
                 allow_missing: bool, dataroot: Optional[str], bootstrap: int, bootstrap_seed: int
                 ) -> Tuple[Dict[str, Any], List[Tuple[Any, Dict[str, PlanningResult]]]]:
    """Several files of one run (test seeds): the first file's document with the tables made the means over the
    seeds and the ``seeds`` block (:mod:`ddeval.eval.seeds`); and (seed, planning results) per file."""
    # no per-file bootstrap: the seed table replaces the files' intervals with the interval of the mean
    scored = [_score_file(p, cache, gt_dir, cards, allow_missing, dataroot, 0, bootstrap_seed) for p in paths]
    seeds = check_one_run([d["meta"] for d, _, _ in scored], paths)
    doc = scored[0][0]
    if doc["planning"]:
        block = seed_block([pl for _, pl, _ in scored], seeds, [os.path.abspath(p) for p in paths], bootstrap,
                           bootstrap_seed)
        apply_seed_means(doc, block)
        doc["bootstrap"] = method_block(bootstrap, bootstrap_seed) if bootstrap > 0 else doc["bootstrap"]
        doc["seeds"] = block
        doc["seed_table"] = format_seeds(block, {c.name: c.reported_col_key for c in cards})
        doc["tables"] = {}  # the per-file paper tables are each seed's; the seed table replaces them
        doc["breakdown_tables"], doc["interval_tables"] = {}, {}
    return doc, [(s, pl) for s, (_, pl, _) in zip(seeds, scored)]


def score(pred_path: Union[str, Sequence[str]], gt_dir: str, protocols: Sequence[str] = ("all",),
          out_dir: Optional[str] = None, split: str = "val", allow_missing: bool = False, overwrite: bool = False,
          dataroot: Optional[str] = None, bootstrap: int = DEFAULT_RESAMPLES,
          bootstrap_seed: int = DEFAULT_SEED) -> Dict[str, Any]:
    """Score a predictions file (or several files of one run, test seeds: the means over seeds and their spread);
    print nothing, return the metrics document (and write it to `out_dir`).

    ``dataroot`` overrides the nuScenes folder the cache index records (only detection scoring reads it);
    ``bootstrap`` resamples (0: no intervals) of the scene bootstrap seeded by ``bootstrap_seed``.
    """
    paths = [pred_path] if isinstance(pred_path, str) else list(pred_path)
    names = list(PROTOCOLS) if "all" in protocols else list(protocols)
    cards = [get_protocol(name) for name in names]  # resolved once; cards travel from here on
    if out_dir:
        check_output_folder(out_dir, "--out")
        if os.path.exists(os.path.join(out_dir, "metrics.json")) and not overwrite:
            raise OutputExistsError(os.path.join(out_dir, "metrics.json"))
    cache = load_gt_cache(gt_dir, split)
    if len(paths) == 1:
        doc, planning, per_mode = _score_file(paths[0], cache, gt_dir, cards, allow_missing, dataroot, bootstrap,
                                              bootstrap_seed)
        csvs = {f"per_sample_{name}.csv": r.per_sample for name, r in planning.items()}
        if per_mode is not None:
            csvs["per_sample_multimode.csv"] = per_mode
    else:
        doc, runs = _score_seeds(paths, cache, gt_dir, cards, allow_missing, dataroot, bootstrap, bootstrap_seed)
        csvs = {f"per_sample_{name}.seed{s}.csv": r.per_sample for s, pl in runs for name, r in pl.items()}
    if out_dir:  # staged next to out_dir, published with metrics.json (what compare reads) last
        with staged_folder(out_dir, "score", last=["metrics.json"]) as stage:
            for name, frame in csvs.items():
                atomic_write_text(os.path.join(stage, name), frame.to_csv(index=False))
            atomic_write_json(os.path.join(stage, "metrics.json"), doc, indent=2, default=float)
    return doc


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pred", required=True, nargs="+",
                   help="predictions file (JSON, see docs/predictions.md); several files of one run (ddeval test "
                        "--seeds) give the means over the seeds, their spread and the interval of the mean")
    p.add_argument("--gt", required=True, help="the folder `ddeval create-data` wrote (holds gt_cache/)")
    p.add_argument("--protocol", default="all", choices=["all", *PROTOCOLS],
                   help="planning protocol (see docs/conventions.md)")
    p.add_argument("--split", default="val", help="GT cache split the predictions are for")
    p.add_argument("--out", default=None, help="folder for metrics.json and per-sample CSVs")
    p.add_argument("--allow-missing", action="store_true", help="score the samples present, report the missing")
    p.add_argument("--overwrite", action="store_true", help="replace an existing metrics.json in --out")
    p.add_argument("--dataroot", default=None,
                   help="nuScenes folder for detection scoring (default: the one the GT cache index records)")
    p.add_argument("--bootstrap", type=non_negative_int, default=DEFAULT_RESAMPLES, metavar="N",
                   help="scene-bootstrap resamples of the 95 %% intervals (0: no intervals)")
    p.add_argument("--bootstrap-seed", type=non_negative_int, default=DEFAULT_SEED, help="seed of the resamples")


def run(args: argparse.Namespace) -> int:
    doc = score(args.pred, args.gt, [args.protocol], args.out, args.split, args.allow_missing, args.overwrite,
                args.dataroot, args.bootstrap, args.bootstrap_seed)
    print(f"model {doc['model']}: {doc['gt']['scored']} of {doc['gt']['samples']} {doc['gt']['split']} samples"
          + ("" if doc["planning"] else " (no planning in the file's tasks)"))
    if doc.get("seed_table"):
        print("\n" + doc["seed_table"])
    for name, table in doc["tables"].items():
        print("\n" + table)
        print("\n" + doc["breakdown_tables"][name])
        if name in doc["interval_tables"]:
            print("\n" + doc["interval_tables"][name])
    if doc.get("multimode"):
        print("\n" + format_multimode(doc["multimode"]))
    lines = format_perception(doc)
    if lines:
        print("\n" + "\n".join(lines))
    if args.out:
        print(f"\nwrote {os.path.join(args.out, 'metrics.json')}")
    return 0
