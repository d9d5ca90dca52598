"""`ddeval score`: a predictions file + the GT cache -> L2 / collision tables under every protocol (+ detection).

Scoring never builds the training pipeline and never runs a model: it reads the predictions file and the GT cache
that `ddeval create-data` wrote. Every number is computed under a named protocol card, recorded in metrics.json.
"""
from __future__ import annotations

import argparse
import json
import os
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from ddeval.data.gt_cache import EGO_STEPS, GTCache, load_gt_cache
from ddeval.errors import InputError, OutputExistsError
from ddeval.eval.predictions import Predictions, load_predictions
from ddeval.metrics.planning import PROTOCOLS, PlanningResult, evaluate_planning
from ddeval.metrics.protocols import get_protocol, select_obstacles

METRICS_SCHEMA = "ddeval.metrics"
METRICS_VERSION = 1
HALF_SECONDS = tuple(f"{0.5 * k:.1f}s" for k in range(1, EGO_STEPS + 1))


# ------------------------------------------------------------------------------------------- obstacles per protocol
def _step_boxes(cache: GTCache, i: int) -> List[tuple]:
    """(boxes (M, 7), names (M,)) of each of the 6 future steps of sample i (empty past the scene end)."""
    a = cache.arrays
    off = a["fut_box_offsets"]
    out = []
    for t in range(EGO_STEPS):
        lo, hi = int(off[i * EGO_STEPS + t]), int(off[i * EGO_STEPS + t + 1])
        out.append((a["fut_boxes"][lo:hi], a["fut_box_names"][lo:hi]))
    return out


def _agents_moved(cache: GTCache, i: int, keep: np.ndarray) -> List[np.ndarray]:
    """VAD's obstacles: the current agents `keep` moved along their GT futures (step t where the mask is 1).

    Heading at step t follows the displacement to that step (the agent's own yaw while it stands still).
    """
    a = cache.arrays
    lo, hi = int(a["agent_offsets"][i]), int(a["agent_offsets"][i + 1])
    boxes, fut, mask = a["agent_boxes"][lo:hi][keep], a["agent_fut"][lo:hi][keep], a["agent_fut_mask"][lo:hi][keep]
    if "agent_fut_yaw" in a:
        yaw = a["agent_fut_yaw"][lo:hi][keep]
    else:
        prev = np.concatenate([boxes[:, None, :2], fut[:, :-1]], axis=1)
        step = fut - prev
        moving = np.linalg.norm(step, axis=-1) > 0.05
        yaw = np.where(moving, np.arctan2(step[..., 1], step[..., 0]), boxes[:, None, 6])
    out = []
    for t in range(EGO_STEPS):
        on = mask[:, t] > 0
        moved = boxes[on].copy()
        moved[:, :2], moved[:, 6] = fut[on, t], yaw[on, t]
        out.append(moved)
    return out


def obstacles(cache: GTCache, protocol: str) -> List[List[np.ndarray]]:
    """N lists of 6 (M, 7) obstacle arrays for `protocol`, from the cache (lidar frame of each sample)."""
    card = get_protocol(protocol)
    out = []
    for i in range(len(cache)):
        if card.obstacles == "vad_current_agents":
            a = cache.arrays
            lo, hi = int(a["agent_offsets"][i]), int(a["agent_offsets"][i + 1])
            keep = select_obstacles(card, a["agent_boxes"][lo:hi], a["agent_names"][lo:hi])
            out.append(_agents_moved(cache, i, keep))
        else:
            out.append([b[select_obstacles(card, b, n)] if len(b) else b.reshape(0, 7)
                        for b, n in _step_boxes(cache, i)])
    return out


# ------------------------------------------------------------------------------------------------------ scoring
def score_planning(preds: Predictions, cache: GTCache, protocols: Sequence[str]) -> Dict[str, PlanningResult]:
    """Evaluate the predicted plans of the cache's samples (in cache order) under each protocol."""
    tokens = [t for t in cache.tokens if t in preds.results]
    index = np.array([cache.index_of(t) for t in tokens], dtype=np.int64)
    plans = preds.plans(tokens).astype(np.float32).reshape(-1, EGO_STEPS, 2)
    gt = cache.arrays["ego_fut"][index].astype(np.float32)
    mask = cache.arrays["ego_fut_mask"][index].astype(np.float32)
    commands = cache.arrays["command"][index]
    results = {}
    for name in protocols:
        boxes = obstacles(cache, name)
        boxes = [boxes[i] for i in index]
        boundaries = [cache[int(i)].boundaries for i in index] if get_protocol(name).name == "bevplanner" else None
        results[name] = evaluate_planning(plans, gt, mask, boxes, protocol=name, tokens=tokens,
                                          commands=commands, boundaries=boundaries)
    return results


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


def metrics_document(pred_path: str, preds: Predictions, cache: GTCache, gt_dir: str,
                     planning: Dict[str, PlanningResult], extra: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
    doc = {"schema": METRICS_SCHEMA, "schema_version": METRICS_VERSION, "predictions": os.path.abspath(pred_path),
           "model": preds.meta.get("model"), "inputs": preds.meta.get("inputs"), "meta": preds.meta,
           "gt": {"dir": os.path.abspath(gt_dir), "split": cache.split, "samples": len(cache),
                  "scored": len([t for t in cache.tokens if t in preds.results])},
           "planning": {name: r.to_dict() for name, r in planning.items()}}
    doc.update(extra or {})
    return doc


def _write_json(path: str, doc: Dict[str, Any]) -> None:
    tmp = f"{path}.partial"
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=2, default=float)
    os.replace(tmp, path)


def _write_csv(path: str, result: PlanningResult) -> None:
    tmp = f"{path}.partial"
    result.per_sample.to_csv(tmp, index=False)
    os.replace(tmp, path)


def score(pred_path: str, gt_dir: str, protocols: Sequence[str] = ("all",), out_dir: Optional[str] = None,
          split: str = "val", allow_missing: bool = False, overwrite: bool = False) -> Dict[str, Any]:
    """Score a predictions file; print nothing, return the metrics document (and write it to `out_dir`)."""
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
    planning = score_planning(preds, cache, names)
    doc = metrics_document(pred_path, preds, cache, gt_dir, planning)
    doc["tables"] = {name: format_table(r) for name, r in planning.items()}
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
        for name, r in planning.items():
            _write_csv(os.path.join(out_dir, f"per_sample_{name}.csv"), r)
        _write_json(os.path.join(out_dir, "metrics.json"), doc)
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


def run(args: argparse.Namespace) -> int:
    doc = score(args.pred, args.gt, [args.protocol], args.out, args.split, args.allow_missing, args.overwrite)
    print(f"model {doc['model']}: {doc['gt']['scored']} of {doc['gt']['samples']} {doc['gt']['split']} samples")
    for table in doc["tables"].values():
        print("\n" + table)
    if args.out:
        print(f"\nwrote {os.path.join(args.out, 'metrics.json')}")
    return 0
