"""``ddeval test``: a model over one split -> a predictions file (:mod:`ddeval.eval.predictions`).

The model is built from the config (``config.model.build()``) and, when given, the checkpoint is loaded strictly
with ``torch.load(weights_only=True)`` (any missing, unexpected or mis-shaped key is one error listing them all). A
model with parameters needs a checkpoint; the sensor-free baselines without parameters (constant velocity, GT
oracle) run without one. Under torchrun every rank takes a contiguous block of whole scenes, rank 0 gathers the
results and writes the file; batches never cross a scene boundary and ``model.reset()`` clears temporal state at
every scene start, so the file is the same for any number of processes.

One call per batch: ``model(batch)`` in eval mode (the :class:`ddeval.interfaces.DrivingModel` contract) returns a
:class:`ddeval.interfaces.Prediction` with a field for each of ``model.tasks`` (default ``("planning",)``):
``plan`` -> ``plan`` (+ candidates, scores, command); ``detection`` (lidar frame) -> nuScenes submission boxes,
global frame, with the info record's lidar2ego / ego2global poses by
:func:`ddeval.metrics.detection.lidar_boxes_to_submission`, SparseDrive's class-range filter and attribute rule,
at most 500 boxes by score; ``map`` -> the map polylines; ``motion`` -> ``Prediction.extras["motion"]`` (per
sample trajectories (D, K, 12, 2) and probabilities (D, K), row i for box i), through the same selection and order
as the boxes. ``meta.tasks`` records the model's tasks, so a perception-only model (stage 1) writes a file without
plans. Each scene starts with ``model.reset()`` and the RNGs seeded by :func:`scene_seed` (``train.seed``, scene
token), so a stochastic model writes the same file for any number of processes. With ``data.loader="features"`` the
batches are the cached planner inputs of ``data.features_dir`` (checked against the model's config and perception
weights first), and the detection / map rows are decoded from the cached perception.

``meta`` (beyond the required fields): ``config`` = the config file's path, ``config_resolved`` = the resolved
config (``config_to_dict``), ``checkpoint`` (absolute path) and ``checkpoint_sha256``, ``checkpoint_iteration``,
``init_from`` (the checkpoint's record of the stage-1 checkpoint it started from, with its sha256, or None),
``feature_cache`` (loader "features": the cache's folder, split, stage-1 checkpoint and perception digest, else None),
``inputs`` = ``model.inputs.to_dict()`` (``command_source`` "gt_future" / "navigation" / "none"), ``model_class``,
``split``, ``num_samples``, ``world_size``, ``ddeval_version``, ``tasks``.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
from typing import Any, Dict, Iterator, List, Mapping, Optional, Tuple

import numpy as np
import torch
from tqdm import tqdm

from ddeval import __version__
from ddeval.fileio import sha256_file
from ddeval.config import config_to_dict
from ddeval.engine import checkpoint as ck
from ddeval.engine import distributed as D
from ddeval.engine.loaders import Source, build_source, infer_loader, scene_batches, to_device
from ddeval.engine.features import check_feature_source
from ddeval.engine.inputs import restricted_batch
from ddeval.errors import InputError, OutputExistsError
from ddeval.interfaces import Detections, PlanOutput, Prediction

log = logging.getLogger("ddeval")


def build_model(experiment: Any, checkpoint: Optional[str], device: torch.device) -> Dict[str, Any]:
    """The model in eval mode with its weights; returns {"model", "checkpoint" (abs path or None), "sha256",
    "iteration"}."""
    model = experiment.model.build()
    info: Dict[str, Any] = {"model": model, "checkpoint": None, "sha256": None, "iteration": None,
                            "init_from": None}
    if checkpoint is None:
        n = sum(p.numel() for p in model.parameters())
        if n:
            raise InputError("--checkpoint", f"a checkpoint for {type(model).__name__} ({n} parameters)",
                             "none", "pass --checkpoint WORK_DIR/iter_*.pt (or the work dir) from `ddeval train`")
    else:
        path = os.path.abspath(ck.resolve_checkpoint(checkpoint))
        obj = ck.load_checkpoint(path)
        _warn_config_change(obj, experiment, path)
        ck.load_model_strict(model, ck.model_state_from(obj, path), f"checkpoint {path}")
        info.update(checkpoint=path, sha256=sha256_file(path), iteration=obj.get("iteration"),
                    init_from=obj.get("init_from"))
    info["model"] = model.to(device).eval()
    return info


def _warn_config_change(obj: Dict[str, Any], experiment: Any, path: str) -> None:
    saved = obj.get("config")
    if not isinstance(saved, str):
        return
    was = json.loads(saved).get("model")
    now = json.loads(json.dumps(config_to_dict(experiment.model)))
    if was is not None and was != now:
        log.warning("checkpoint %s was trained with another model config (%s); loading it strictly anyway",
                    path, _diff(was, now))


def _diff(a: Dict[str, Any], b: Dict[str, Any]) -> str:
    keys = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    return ", ".join(f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in keys[:6])


def sample_results(out: PlanOutput, batch: Mapping[str, Any], uses_command: bool) -> Dict[str, Dict[str, Any]]:
    """Per-token result dicts from a PlanOutput: plan (T, 2), optional candidates (M, T, 2), scores (M,), command."""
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


def model_tasks(model: Any) -> Tuple[str, ...]:
    """``model.tasks`` checked against the predictions file's task names (default: planning only)."""
    from ddeval.eval.predictions import TASKS

    tasks = tuple(getattr(model, "tasks", ("planning",)))
    if not tasks or any(t not in TASKS for t in tasks):
        raise InputError(f"{type(model).__name__}.tasks", f"a non-empty subset of {list(TASKS)}", repr(tasks))
    return tasks


def _numpy(value: Any) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    return np.asarray(value, dtype=np.float64)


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
    from ddeval.eval.predictions import MOTION_HORIZON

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


def _in_class_range(boxes: np.ndarray, names: List[str], info: Mapping[str, Any],
                    class_range: Optional[Mapping[str, float]]) -> np.ndarray:
    """(N,) bool: the box centre's ego-frame planar distance is within its class range (all True without ranges)."""
    if class_range is None:
        return np.ones(len(boxes), dtype=bool)
    from ddeval.geometry import quat_to_matrix

    centre = boxes[:, :3] @ quat_to_matrix(info["lidar2ego_rotation"]).T + np.asarray(info["lidar2ego_translation"])
    return np.linalg.norm(centre[:, :2], axis=1) <= np.array([class_range[n] for n in names], dtype=np.float64)


def _submission_boxes(det: Detections, info: Mapping[str, Any],
                      class_range: Optional[Mapping[str, float]]) -> Tuple[List[Dict[str, Any]], np.ndarray]:
    """One sample's lidar-frame boxes -> at most MAX_BOXES submission boxes (global frame), best first, and the
    rows of ``det`` they come from (so that per-box outputs such as motion stay aligned)."""
    from ddeval.eval.predictions import MAX_BOXES
    from ddeval.metrics.detection import lidar_boxes_to_submission

    boxes, scores = _numpy(det.boxes).reshape(-1, 9), _numpy(det.scores).reshape(-1)
    names = list(det.names)
    rows = np.nonzero(_in_class_range(boxes, names, info, class_range))[0]
    sub = lidar_boxes_to_submission(boxes[rows], scores[rows], [names[i] for i in rows],
                                    info["lidar2ego_translation"], info["lidar2ego_rotation"],
                                    info["ego2global_translation"], info["ego2global_rotation"], class_range=None)
    order = sorted(range(len(sub)), key=lambda j: -sub[j]["detection_score"])[:MAX_BOXES]
    return [sub[j] for j in order], rows[np.asarray(order, dtype=np.int64)]


def _detection_class_range() -> Dict[str, float]:
    """The devkit config's class ranges (SparseDrive filters its boxes with them before writing)."""
    from nuscenes.eval.common.config import config_factory

    return dict(config_factory("detection_cvpr_2019").class_range)


def scene_seed(seed: int, scene_token: str) -> int:
    """The RNG seed of one scene in ``ddeval test``: a pure function of the config seed and the scene, so a
    stochastic model draws the same numbers for a scene on any rank of any number of processes."""
    digest = hashlib.sha256(f"{int(seed)}:{scene_token}".encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


def scene_stream(model: Any, source: Source, batches: List[List[int]], ctx: D.DistContext, workers: int = 0,
                 progress: bool = True, seed: int = 0, desc: str = "test") -> Iterator[Tuple[List[int], Any]]:
    """This rank's (indices, batch) in order (a tqdm bar on rank 0); at every scene's first frame the model is reset
    and python / numpy / torch are seeded with :func:`scene_seed` (batches never cross scenes: ``scene_batches``)."""
    from ddeval.engine.train import seed_everything

    loader = infer_loader(source, batches, workers)
    if loader is None:
        return
    bar = tqdm(loader, total=len(batches), desc=desc, unit="batch", disable=not (progress and ctx.is_main))
    scene_of = [str(i["scene_token"]) for i in source.infos]
    current_scene = None
    for indices, batch in zip(batches, bar):
        if scene_of[indices[0]] != current_scene:
            current_scene = scene_of[indices[0]]
            model.reset()
            seed_everything(scene_seed(seed, current_scene))
        yield indices, batch


def predict(model: Any, source: Source, batches: List[List[int]], ctx: D.DistContext, workers: int = 0,
            progress: bool = True, seed: int = 0) -> Dict[str, Dict[str, Any]]:
    """Run ``model`` over this rank's batches; token -> result (the fields of ``model.tasks``), through
    :func:`scene_stream` (reset and seeding at every scene start)."""
    results: Dict[str, Dict[str, Any]] = {}
    tasks = model_tasks(model)
    perception = any(t != "planning" for t in tasks)
    infos = {str(i["token"]): i for i in source.infos} if perception else {}
    class_range = _detection_class_range() if "detection" in tasks else None
    uses_command = bool(getattr(model.inputs, "command", False))
    with torch.inference_mode():
        for _, batch in scene_stream(model, source, batches, ctx, workers, progress, seed):
            tokens = [str(t) for t in batch["token"]]
            pred = infer_batch(model, restricted_batch(to_device(batch, ctx.device), model), tasks)
            part = (perception_results(pred, tokens, infos, class_range, "motion" in tasks) if perception
                    else {t: {} for t in tokens})
            if "planning" in tasks:
                for t, r in sample_results(pred.plan, batch, uses_command).items():
                    part[t].update(r)
            results.update(part)
    return results


def infer_batch(model: Any, batch: Mapping[str, Any], tasks: Tuple[str, ...]) -> Prediction:
    """``model(batch)`` in eval mode, checked: a Prediction with the field of every task for every sample."""
    name = type(model).__name__
    pred = model(batch)
    if not isinstance(pred, Prediction):
        raise InputError(f"{name}(batch) in eval mode", "a ddeval.interfaces.Prediction (DrivingModel.infer)",
                         type(pred).__name__, "derive the model from ddeval.interfaces.DrivingModel")
    try:
        pred.check(tasks, len(batch["token"]), f"{name}(batch)")
    except ValueError as exc:
        raise InputError(f"{name}(batch)", f"a Prediction for tasks {list(tasks)}", str(exc)) from None
    return pred


def make_test_meta(experiment: Any, model: Any, info: Dict[str, Any], config_path: Optional[str], split: str,
                   n: int, ctx: D.DistContext) -> Dict[str, Any]:
    """The predictions file's meta block (see the module docstring)."""
    from ddeval.eval.predictions import COMMAND_SOURCES, make_meta

    inputs = dict(model.inputs.to_dict())
    source = inputs.get("command_source")
    if source not in COMMAND_SOURCES:  # a free-text description: the engine's batches derive it from the GT
        source = "gt_future" if inputs.get("command") else "none"
    meta = make_meta(str(experiment.name), checkpoint=info["checkpoint"],
                     config=os.path.abspath(config_path) if config_path else None,
                     camera=bool(inputs.get("camera")), ego_status=bool(inputs.get("ego_status")),
                     command=bool(inputs.get("command")), command_source=source, tasks=list(model_tasks(model)))
    meta["inputs"] = {**inputs, "command_source": source}
    meta.update(checkpoint_sha256=info["sha256"], checkpoint_iteration=info["iteration"],
                init_from=info.get("init_from"), feature_cache=info.get("feature_cache"),
                config_resolved=config_to_dict(experiment), model_class=f"{type(model).__module__}:"
                f"{type(model).__qualname__}", split=split, num_samples=n, world_size=ctx.world_size,
                ddeval_version=__version__)
    return meta


def run_test(experiment: Any, out: str, checkpoint: Optional[str] = None, infos_dir: Optional[str] = None,
             split: Optional[str] = None, config_path: Optional[str] = None, overwrite: bool = False,
             device: str = "auto", progress: bool = True, ctx: Optional[D.DistContext] = None) -> Dict[str, Any]:
    """Write the predictions of ``experiment.model`` over ``split`` to ``out``; returns a summary dict (rank 0:
    path, samples, seconds; other ranks: their sample count)."""
    import time

    t0 = time.time()
    if os.path.exists(out) and not overwrite:
        raise OutputExistsError(out)
    own = ctx is None
    ctx = ctx or D.init_distributed(device)
    try:
        if infos_dir is not None:
            experiment = dataclasses.replace(experiment, data=dataclasses.replace(experiment.data,
                                                                                  infos_dir=infos_dir))
        split = split or experiment.data.test_split
        info = build_model(experiment, checkpoint, ctx.device)
        source = build_source(experiment.data, split, train=False)
        info["feature_cache"] = check_feature_source(source, experiment, info["model"])
        batches = scene_batches(source, experiment.data.batch_size, ctx.rank, ctx.world_size)
        mine = predict(info["model"], source, batches, ctx, int(experiment.data.num_workers), progress,
                       seed=int(getattr(getattr(experiment, "train", None), "seed", 0)))
        gathered = D.all_gather_objects(mine, ctx)
        summary: Dict[str, Any] = {"samples": len(mine)}
        if ctx.is_main:
            summary = _write(gathered, source, experiment, info, config_path, split, out, overwrite, ctx)
            summary["seconds"] = round(time.time() - t0, 2)
        D.barrier(ctx)
        return summary
    finally:
        if own:
            D.shutdown(ctx)


def _write(gathered: List[Dict[str, Dict[str, Any]]], source: Source, experiment: Any, info: Dict[str, Any],
           config_path: Optional[str], split: str, out: str, overwrite: bool, ctx: D.DistContext) -> Dict[str, Any]:
    from ddeval.eval.predictions import write_predictions

    merged: Dict[str, Dict[str, Any]] = {}
    for part in gathered:
        merged.update(part)
    missing = [t for t in source.tokens if t not in merged]
    if missing:
        raise InputError("inference", f"a prediction for each of the {len(source.tokens)} samples",
                         f"{len(missing)} missing (e.g. {missing[0]})")
    ordered = {t: merged[t] for t in source.tokens}
    meta = make_test_meta(experiment, info["model"], info, config_path, split, len(ordered), ctx)
    write_predictions(out, meta, ordered, overwrite=overwrite)
    log.debug("wrote %d predictions of %s (%s split) to %s", len(ordered), experiment.name, split, out)
    return {"path": out, "samples": len(ordered), "split": split, "model": experiment.name}
