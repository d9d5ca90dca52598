"""A model's :class:`ddeval.interfaces.Prediction` -> the predictions file's result fields (:mod:`.predictions`).

One function per section of a result: :func:`plan_results` (``plan``, ``candidates``, ``scores``, ``command``),
:func:`perception_results` (``detection``: nuScenes submission boxes in the global frame by the info record's
lidar2ego / ego2global poses, SparseDrive's class-range filter, at most ``MAX_BOXES`` by score; ``map``: lidar-frame
polylines; ``motion``: the forecast rows of the boxes written, in the same order), and :func:`batch_results` for one
batch of any model's tasks. Values become float64 numpy arrays; :func:`.predictions.write_predictions` serialises
them.
"""
from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional, Tuple

import numpy as np
import torch

from ddeval.data.nuscenes_tables import detection_class_range
from ddeval.errors import InputError
from ddeval.eval.predictions import MAX_BOXES, MOTION_HORIZON, TASKS
from ddeval.interfaces import Detections, PlanOutput, Prediction
from ddeval.metrics.submission import in_class_range, lidar_boxes_to_submission


def model_tasks(model: Any) -> Tuple[str, ...]:
    """``model.tasks`` checked against the predictions file's task names (default: planning only)."""
    tasks = tuple(getattr(model, "tasks", ("planning",)))
    if not tasks or any(t not in TASKS for t in tasks):
        raise InputError(f"{type(model).__name__}.tasks", f"a non-empty subset of {list(TASKS)}", repr(tasks))
    return tasks


def _numpy(value: Any) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    return np.asarray(value, dtype=np.float64)


def plan_results(out: PlanOutput, batch: Mapping[str, Any], uses_command: bool) -> Dict[str, Dict[str, Any]]:
    """Per-token planning fields: plan (T, 2), optional candidates (M, T, 2) with scores (M,), and the command the
    planner read (an index; only when ``uses_command``)."""
    plan = out.plan.detach().float().cpu().numpy().astype(np.float64)
    cands = None if out.candidates is None else out.candidates.detach().float().cpu().numpy().astype(np.float64)
    scores = None if out.scores is None else out.scores.detach().float().cpu().numpy().astype(np.float64)
    command = batch.get("command") if uses_command else None
    results: Dict[str, Dict[str, Any]] = {}
    for i, token in enumerate(batch["token"]):
        r: Dict[str, Any] = {"plan": plan[i]}
        if cands is not None:
            r["candidates"] = cands[i]
            if scores is not None:
                r["scores"] = scores[i]
        if isinstance(command, torch.Tensor):
            r["command"] = int(command[i])
        results[str(token)] = r
    return results


def perception_results(pred: Prediction, tokens: List[str], infos: Mapping[str, Mapping[str, Any]],
                       class_range: Optional[Mapping[str, float]] = None,
                       motion: bool = False) -> Dict[str, Dict[str, Any]]:
    """A Prediction's ``detection`` (lidar frame) and ``map`` -> per-token result fields ``detection`` (submission
    boxes, global frame, by the info's poses) and ``map`` (lidar frame, numpy points); with ``motion``, also
    ``motion`` from ``pred.extras["motion"]``: the forecast rows of the boxes written, in the same order."""
    results: Dict[str, Dict[str, Any]] = {str(t): {} for t in tokens}
    forecasts = motion_extras(pred, len(tokens)) if motion else None
    if pred.detection is not None:
        for i, (token, det) in enumerate(zip(tokens, pred.detection)):
            boxes, rows = _submission_boxes(det, infos[token], class_range)
            results[str(token)]["detection"] = boxes
            if forecasts is not None:
                results[str(token)]["motion"] = {k: _numpy(forecasts[i][k])[rows]
                                                 for k in ("trajectories", "probabilities")}
    if pred.map is not None:
        for token, mp in zip(tokens, pred.map):
            results[str(token)]["map"] = [{"label": str(label), "points": pts, "score": float(score)}
                                          for label, pts, score in zip(mp.labels, _numpy(mp.points),
                                                                       _numpy(mp.scores))]
    return results


def motion_extras(pred: Prediction, batch_size: int) -> List[Mapping[str, Any]]:
    """``pred.extras["motion"]`` checked: per sample {"trajectories" (D, K, 12, 2), "probabilities" (D, K)}, D =
    that sample's detection boxes (row i forecasts box i)."""
    forecasts = pred.extras.get("motion")
    where = "Prediction.extras['motion'] (task 'motion')"
    if not isinstance(forecasts, (list, tuple)) or len(forecasts) != batch_size or pred.detection is None:
        raise InputError(where, f"a list of {batch_size} per-sample forecasts next to the detections",
                         type(forecasts).__name__ if not isinstance(forecasts, (list, tuple)) else
                         f"{len(forecasts)} forecasts, detection {'given' if pred.detection is not None else 'none'}")
    for f, det in zip(forecasts, pred.detection):
        traj, prob = tuple(f["trajectories"].shape), tuple(f["probabilities"].shape)
        n = len(det.names)
        if len(traj) != 4 or traj[0] != n or traj[2:] != (MOTION_HORIZON, 2) or prob != traj[:2]:
            raise InputError(where, f"trajectories ({n}, K, {MOTION_HORIZON}, 2) and probabilities ({n}, K) for "
                             f"{n} boxes", f"{traj} and {prob}")
    return list(forecasts)


def _submission_boxes(det: Detections, info: Mapping[str, Any],
                      class_range: Optional[Mapping[str, float]]) -> Tuple[List[Dict[str, Any]], np.ndarray]:
    """One sample's lidar-frame boxes -> at most MAX_BOXES submission boxes (global frame), best first, and the
    rows of ``det`` they come from (so that per-box outputs such as motion stay aligned)."""
    boxes, scores = _numpy(det.boxes).reshape(-1, 9), _numpy(det.scores).reshape(-1)
    names = list(det.names)
    rows = np.nonzero(in_class_range(boxes, names, info["lidar2ego_translation"], info["lidar2ego_rotation"],
                                     class_range))[0]
    sub = lidar_boxes_to_submission(boxes[rows], scores[rows], [names[i] for i in rows],
                                    info["lidar2ego_translation"], info["lidar2ego_rotation"],
                                    info["ego2global_translation"], info["ego2global_rotation"], class_range=None)
    order = sorted(range(len(sub)), key=lambda j: -sub[j]["detection_score"])[:MAX_BOXES]
    return [sub[j] for j in order], rows[np.asarray(order, dtype=np.int64)]


class ResultBuilder:
    """Turns each batch's Prediction of one model into result fields, for that model's tasks.

    ``infos``: the split's info records (their poses place the detection boxes); ``uses_command``: whether the
    planner declared the command as an input (then each plan records the command it read)."""

    def __init__(self, tasks: Tuple[str, ...], infos: List[Mapping[str, Any]], uses_command: bool) -> None:
        self.tasks = tasks
        self.perception = any(t != "planning" for t in tasks)
        self.infos = {str(i["token"]): i for i in infos} if self.perception else {}
        # SparseDrive filters its boxes with the devkit config's class ranges before writing them
        self.class_range = detection_class_range() if "detection" in tasks else None
        self.uses_command = uses_command

    def __call__(self, pred: Prediction, batch: Mapping[str, Any]) -> Dict[str, Dict[str, Any]]:
        """token -> result fields of one batch."""
        tokens = [str(t) for t in batch["token"]]
        part = (perception_results(pred, tokens, self.infos, self.class_range, "motion" in self.tasks)
                if self.perception else {t: {} for t in tokens})
        if "planning" in self.tasks:
            for t, r in plan_results(pred.plan, batch, self.uses_command).items():
                part[t].update(r)
        return part
