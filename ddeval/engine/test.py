"""``ddeval test``: a model over one split -> a predictions file (:mod:`ddeval.eval.predictions`). This module only
orchestrates: the model and its checkpoint, the loop (reset, per-scene seed, the one checked call per batch, device
moves, sharding across torchrun ranks) are :mod:`ddeval.engine.inference`; the conversion of each batch's
:class:`ddeval.interfaces.Prediction` into result fields is :mod:`ddeval.eval.results`; rank 0 gathers the results
and writes the file, which is the same for any number of processes.

A model with parameters needs a checkpoint (loaded strictly, ``weights_only``); the sensor-free baselines without
parameters (constant velocity, GT oracle) run without one. ``meta.tasks`` records the model's tasks, so a
perception-only model (stage 1) writes a file without plans. With ``data.loader="features"`` the batches are the
cached planner inputs of ``data.features_dir`` (checked against the model's config and perception weights first),
and the detection / map rows are decoded from the cached perception.

``meta`` (beyond the required fields): ``config`` = the config file's path, ``config_resolved`` = the resolved
config (``config_to_dict``), ``checkpoint`` (absolute path) and ``checkpoint_sha256``, ``checkpoint_iteration``,
``init_from`` (the checkpoint's record of the stage-1 checkpoint it started from, with its sha256, or None),
``feature_cache`` (loader "features": the cache's folder, split, stage-1 checkpoint and perception digest, else None),
``inputs`` = ``model.inputs.to_dict()`` (``command_source`` "gt_future" / "navigation" / "none"; on loader
"gt_perception" also ``perception: "ground_truth"``, ``perception_noise`` and ``image_features``), ``model_class``,
``split``, ``num_samples``, ``world_size``, ``ddeval_version``, ``tasks``.
"""
from __future__ import annotations

import dataclasses
import logging
import os
from typing import Any, Dict, List, Optional

from ddeval import __version__
from ddeval.config import config_to_dict
from ddeval.engine import distributed as D
from ddeval.engine.features import check_feature_source
from ddeval.engine.gt_track import perception_inputs
from ddeval.engine.inference import build_model, infer_batch, run_model, shard
from ddeval.engine.loaders import Source, build_source
from ddeval.errors import InputError, OutputExistsError
from ddeval.eval.results import ResultBuilder, model_tasks

log = logging.getLogger("ddeval")


def predict(model: Any, source: Source, batches: List[List[int]], ctx: D.DistContext, workers: int = 0,
            progress: bool = True, seed: int = 0) -> Dict[str, Dict[str, Any]]:
    """Run ``model`` over this rank's batches through the inference loop (:func:`ddeval.engine.inference.run_model`:
    reset and seeding at every scene start); token -> result fields of ``model.tasks``."""
    tasks = model_tasks(model)
    to_results = ResultBuilder(tasks, source.infos, bool(getattr(model.inputs, "command", False)))
    results: Dict[str, Dict[str, Any]] = {}
    for _, batch, pred in run_model(model, source, batches, ctx, lambda b: infer_batch(model, b, tasks), workers,
                                    progress, seed):
        results.update(to_results(pred, batch))
    return results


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
    meta["inputs"] = {**inputs, "command_source": source, **perception_inputs(experiment.data, model)}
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
        batches = shard(source, experiment.data.batch_size, ctx)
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
