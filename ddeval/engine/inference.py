"""The one inference loop: a model from its checkpoint, run scene by scene over this rank's share of a split.

Used by ``ddeval test`` (:mod:`ddeval.engine.test`), ``ddeval cache-features`` (:mod:`ddeval.engine.features`) and
the scripts that run models for timing. What it guarantees, for any number of processes:

- **sharding**: :func:`shard` gives every rank a contiguous block of whole scenes (``loaders.scene_batches``), so
  batches never cross a scene boundary;
- **reset and seeding**: at each scene's first frame ``model.reset()`` clears temporal state and python / numpy /
  torch are seeded with :func:`ddeval.engine.seeding.scene_seed` (config seed, scene token), so a stochastic model
  draws the same numbers for a scene wherever it runs;
- **device moves**: every batch reaches the call on ``ctx.device``;
- **declared inputs only**: the call gets :func:`ddeval.engine.inputs.restricted_batch` of the batch, so reading a
  field the model's ``InputSpec`` does not declare fails the run (exit 2; ``targets=True`` for the feature cache,
  which stores the training targets);
- **one call per batch**, in eval mode under ``torch.inference_mode``: ``model(batch)`` checked by
  :func:`infer_batch` (a :class:`ddeval.interfaces.Prediction` with every task's field for every sample), or the
  caller's own call (``model.planner_inputs`` for the feature cache).
"""
from __future__ import annotations

import json
import logging
import os
from typing import Any, Callable, Dict, Iterator, List, Mapping, Optional, Tuple

import torch
from tqdm import tqdm

from ddeval.config import config_to_dict
from ddeval.engine import checkpoint as ck
from ddeval.engine import distributed as D
from ddeval.engine.inputs import restricted_batch
from ddeval.engine.loaders import Source, infer_loader, scene_batches, to_device
from ddeval.engine.seeding import scene_seed, seed_everything
from ddeval.errors import InputError
from ddeval.engine.gt_track import switch_to_gt_perception
from ddeval.fileio import sha256_file
from ddeval.interfaces import Prediction

log = logging.getLogger("ddeval")


def build_model(experiment: Any, checkpoint: Optional[str], device: torch.device) -> Dict[str, Any]:
    """The model in eval mode on ``device`` with its weights (loaded strictly, ``weights_only``); returns {"model",
    "checkpoint" (abs path or None), "sha256", "iteration", "init_from"}. A model with parameters needs a checkpoint;
    the parameter-free baselines run without one."""
    model = experiment.model.build()
    switch_to_gt_perception(model, experiment.data)  # before the weights load: the GT track's encoders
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


def shard(source: Source, batch_size: int, ctx: D.DistContext) -> List[List[int]]:
    """This rank's index batches: a contiguous block of whole scenes, cut into batches of ``batch_size``."""
    return scene_batches(source, batch_size, ctx.rank, ctx.world_size)


def scene_stream(model: Any, source: Source, batches: List[List[int]], ctx: D.DistContext, workers: int = 0,
                 progress: bool = True, seed: int = 0, desc: str = "test") -> Iterator[Tuple[List[int], Any]]:
    """(indices, batch on ``ctx.device``) of ``batches`` in order (a tqdm bar on rank 0); at every scene's first
    frame the model is reset and the RNGs seeded with :func:`scene_seed` (``batches`` never cross scenes)."""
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
        yield indices, to_device(batch, ctx.device)


def run_model(model: Any, source: Source, batches: List[List[int]], ctx: D.DistContext,
              call: Callable[[Mapping[str, Any]], Any], workers: int = 0, progress: bool = True, seed: int = 0,
              desc: str = "test", targets: bool = False) -> Iterator[Tuple[List[int], Any, Any]]:
    """(indices, batch, ``call(restricted batch)``) for every batch of :func:`scene_stream`, under
    ``torch.inference_mode``; the call sees only the fields ``model.inputs`` declares (plus the training targets
    with ``targets``), the loop's caller gets the whole batch."""
    with torch.inference_mode():
        for indices, batch in scene_stream(model, source, batches, ctx, workers, progress, seed, desc):
            yield indices, batch, call(restricted_batch(batch, model, targets=targets))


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
