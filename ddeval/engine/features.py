"""``ddeval cache-features``: run stage 1 once over a split and store what the planner consumes; and what
``ddeval train`` does differently on such a cache (``data.loader="features"``: perception frozen, planner only).

The command builds the (stage-2) model of the config, loads the stage-1 checkpoint the way ``model.init_from`` is
loaded (:func:`ddeval.engine.checkpoint.load_init_weights`: strict on perception, the planner's own keys may be
missing), and runs it in eval mode over the split's camera dataset (test-time preprocessing, no augmentation), one
frame per call, scene by scene (``model.reset()`` at every scene start, as ``ddeval test``), on one process. Each
frame's ``model.planner_inputs(batch)`` is written as one sample file into a staged folder that is published as
``OUT/<split>`` at the end (:mod:`ddeval.data.feature_cache`); ``--overwrite`` is needed to replace a cache.
"""
from __future__ import annotations

import dataclasses
import logging
import os
import time
from typing import Any, Dict, List, Optional

import torch

from ddeval import __version__
from ddeval.data import feature_cache as fc
from ddeval.engine import checkpoint as ck
from ddeval.engine.distributed import DistContext, resolve_device
from ddeval.engine.inference import run_model, shard
from ddeval.engine.loaders import build_source
from ddeval.errors import InputError, OutputExistsError
from ddeval.fileio import staged_folder

log = logging.getLogger("ddeval")


def _require(model: Any, method: str, what: str) -> None:
    if not callable(getattr(model, method, None)):
        raise InputError(f"model {type(model).__name__}", f"a model with {method}() ({what})", "none",
                         "use a stage-2 planner config (e.g. configs/tiny_stage2.py)")


def check_stage1_checkpoint(checkpoint: str) -> None:
    """Refuse a ``--checkpoint`` path with nothing there."""
    if not os.path.exists(checkpoint):
        raise InputError(f"--checkpoint {checkpoint}", "a stage-1 checkpoint file or training work dir",
                         "nothing there", "train stage 1 first (`ddeval train CONFIG --work-dir W`) or fix the path")


def check_target(out: str, split: str, overwrite: bool) -> str:
    """``out/<split>``, refused when it is a non-empty folder and not ``overwrite``."""
    target = fc.split_dir(out, split)
    if os.path.isdir(target) and os.listdir(target) and not overwrite:
        raise OutputExistsError(target)
    return target


def cache_features(experiment: Any, checkpoint: str, split: str, out: str, overwrite: bool = False,
                   device: str = "auto", progress: bool = True) -> Dict[str, Any]:
    """Write the feature cache of ``split`` to ``out/<split>``; returns {"path", "samples", "bytes",
    "bytes_per_sample", "seconds"}."""
    t0 = time.time()
    target = check_target(out, split, overwrite)
    key = fc.cache_key(experiment)
    model = experiment.model.build()
    _require(model, "planner_inputs", "what its planner consumes, for the feature cache")
    check_stage1_checkpoint(checkpoint)
    path = os.path.abspath(ck.resolve_checkpoint(checkpoint))
    init = ck.load_init_weights(model, path, key="--checkpoint")
    ctx = DistContext(device=resolve_device(device))
    model = model.to(ctx.device).eval()
    data = dataclasses.replace(experiment.data, loader="images")
    source = build_source(data, split, train=False)
    header = {"split": split, "key": key, "key_sha256": fc.key_sha256(key),
              "perception_sha256": fc.weights_digest(model),
              "checkpoint": {k: init[k] for k in ("path", "sha256", "iteration")},
              "model_class": f"{type(model).__module__}:{type(model).__qualname__}", "ddeval_version": __version__,
              "torch_version": str(torch.__version__), "created": time.time()}
    with staged_folder(target, "cache-features", last=(fc.MANIFEST,), prune=(fc.SAMPLES,)) as stage:
        manifest = _write_samples(model, source, ctx, fc.CacheWriter(stage), header, experiment, progress)
    summary = {"path": target, "samples": manifest["num_samples"], "bytes": manifest["bytes"],
               "bytes_per_sample": manifest["bytes_per_sample"], "seconds": round(time.time() - t0, 2)}
    log.info("feature cache %s: %d samples, %.1f MB (%.0f bytes per sample)", target, summary["samples"],
             summary["bytes"] / 1e6, summary["bytes_per_sample"])
    return summary


def _write_samples(model: Any, source: Any, ctx: DistContext, writer: fc.CacheWriter, header: Dict[str, Any],
                   experiment: Any, progress: bool) -> Dict[str, Any]:
    seed = int(getattr(getattr(experiment, "train", None), "seed", 0))
    for indices, _, inputs in run_model(model, source, shard(source, 1, ctx), ctx, model.planner_inputs,
                                        int(experiment.data.num_workers), progress, seed, desc="cache-features",
                                        targets=True):
        writer.add(inputs, [source.infos[i] for i in indices], [int(source.scene_id[i]) for i in indices])
    return writer.finish(header)


# ------------------------------------------------------------------------------------------------ training on it
def features_init_from(experiment: Any) -> str:
    """The stage-1 checkpoint a loader-"features" run loads: ``model.init_from`` when set, else the one the
    training split's cache was made from (its perception is checked against the cache after loading)."""
    cache = fc.open_feature_cache(experiment.data.features_dir, experiment.data.train_split)
    value = getattr(experiment.model, "init_from", None)
    if isinstance(value, str) and value.strip().lower() == ck.INIT_NONE:
        raise InputError(ck.INIT_KEY, "the stage-1 weights of the feature cache (data.loader='features' trains the "
                         "planner on frozen perception)", "none", f"leave {ck.INIT_KEY} unset (the cache's "
                         "checkpoint is used) or name that checkpoint")
    if isinstance(value, str) and value.strip():
        return ck.resolve_init_from(value)
    recorded = cache.manifest.get("checkpoint", {}).get("path")
    if not recorded or not os.path.isfile(recorded):
        raise InputError(f"feature cache {cache.folder}", "its stage-1 checkpoint at the recorded path",
                         f"nothing at {recorded}", f"--set {ck.INIT_KEY}=PATH of that checkpoint (or a copy)")
    return recorded


def freeze_for_features(model: Any) -> List[str]:
    """Freeze the perception of a model that trains on cached features; returns the names that still train."""
    _require(model, "freeze_perception", "planner-only training on cached features")
    names = model.freeze_perception()
    if not names:
        raise InputError(f"model {type(model).__name__}", "planner parameters to train on cached features", "none")
    log.info("data.loader='features': perception frozen, %d planner tensors train (%d parameters)", len(names),
             sum(p.numel() for p in model.parameters() if p.requires_grad))
    return names


def check_feature_source(source: Any, experiment: Any, model: Any) -> Optional[Dict[str, Any]]:
    """For loader "features" (``ddeval train`` and ``ddeval test``): the cache must match the model's config and
    perception weights; returns its record (None for other loaders)."""
    if experiment.data.loader != "features":
        return None
    fc.check_compatible(source.dataset.cache, experiment, model)
    return fc.feature_record(source.dataset.cache)
