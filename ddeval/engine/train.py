"""``ddeval train``: the iteration-based training loop (AdamW, warm-up + cosine, clipping, AMP on CUDA, NaN guard,
atomic resumable checkpoints, torch.distributed).

One iteration: set the lr of iteration ``it``; ``model(batch)`` in training mode (the module's ``__call__``, i.e.
``DrivingModel.loss`` through :class:`~torch.nn.parallel.DistributedDataParallel` under torchrun) under autocast
(CUDA + ``train.amp``); the total loss is the sum of the entries whose name contains ``"loss"`` (the others are
only logged); the losses are averaged over processes; if any is nan / inf the step is skipped on every process
(no backward), logged, and the run stops with :class:`NonFiniteLossError` after ``train.max_nonfinite_steps``
skips in a row; else backward (DDP averages the gradients over processes; a parameter no process used keeps
``grad = None`` and AdamW leaves it alone, as on one process), unscaled, clipped to ``train.grad_clip`` (a
non-finite norm on any process skips the step on all), optimiser step. Checkpoints hold the unwrapped module's
``state_dict``. Checkpoints every ``train.checkpoint_interval`` iterations and at the end
(:mod:`ddeval.engine.checkpoint`); ``resume=True`` continues from the latest one exactly: same weights, optimiser,
loss scale, RNG streams, sampler position and skip counter, so the final weights are bit-identical to those of an
uninterrupted run (deterministic mode, same hardware and process count).

With ``data.loader="features"`` (a ``ddeval cache-features`` output) the batches are cached perception outputs: the
model's perception is loaded from the cache's stage-1 checkpoint (or ``model.init_from``), frozen
(``freeze_perception``: only the planner's parameters reach the optimiser), checked against the cache (config and
weights digest, :func:`ddeval.data.feature_cache.check_compatible`), and only the planner runs.
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import time
from dataclasses import dataclass, field
from typing import Any, Dict, Iterator, List, Optional, Tuple

import numpy as np
import torch

from ddeval import __version__
from ddeval.config import ConfigError, config_to_dict
from ddeval.engine import checkpoint as ck
from ddeval.engine import distributed as D
from ddeval.engine.features import check_feature_source, features_init_from, freeze_for_features
from ddeval.engine.gt_track import switch_to_gt_perception
from ddeval.engine.loaders import build_source, make_train_sampler, to_device
from ddeval.engine.seeding import seed_everything
from ddeval.engine.train_log import JsonlLog, Meter, Progress, eta_seconds
from ddeval.engine.optim import Schedule, WarmupCosineLR, build_optimizer, clip_gradients, trainable_parameters
from ddeval.errors import DdevalError, InputError
from ddeval.fileio import atomic_write_text

log = logging.getLogger("ddeval")

#: Config keys that may change between a run and its resume (bookkeeping); anything else is refused.
RESUME_MAY_CHANGE = ("train.checkpoint_interval", "train.log_interval", "train.max_nonfinite_steps",
                     "data.num_workers", "data.infos_dir", "train.iterations", "train.find_unused_parameters",
                     "model.init_from",  # init_from: applied at iteration 0 only, never on resume
                     "data.features_dir")  # where the feature cache lies (its content is checked on every start)


class NonFiniteLossError(DdevalError):
    """Too many consecutive steps with a nan / inf loss or gradient."""


@dataclass
class TrainResult:
    """What a finished run reports (rank 0's view)."""

    work_dir: str
    iterations: int
    checkpoint: Optional[str]
    losses: Dict[str, float] = field(default_factory=dict)  # last logged interval means
    skipped: int = 0
    sec_per_iter: float = 0.0


@contextlib.contextmanager
def determinism(enabled: bool) -> Iterator[None]:
    """Deterministic kernels for the duration of a run (restores the previous setting afterwards)."""
    before = torch.are_deterministic_algorithms_enabled(), torch.backends.cudnn.deterministic
    if enabled:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True)
        torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = True, False
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before[0])
        torch.backends.cudnn.deterministic = before[1]


def flatten_config(d: Any, prefix: str = "") -> Dict[str, Any]:
    """``{"train.lr": 1e-3, ...}`` from a ``config_to_dict`` tree (JSON-normalised leaves)."""
    if isinstance(d, dict):
        out: Dict[str, Any] = {}
        for k, v in d.items():
            out.update(flatten_config(v, f"{prefix}.{k}" if prefix else k))
        return out
    return {prefix: json.loads(json.dumps(d))}


def total_loss(losses: Dict[str, torch.Tensor], model_name: str) -> Tuple[torch.Tensor, List[str], torch.Tensor]:
    """(total, names, values): total = sum of entries named ``*loss*``; values (1 + len(names),) float32 =
    [total, each entry] detached, in sorted-name order (the same on every rank)."""
    if not isinstance(losses, dict) or not losses:
        raise InputError(f"{model_name}.loss(batch)", "a non-empty dict of scalar tensors", repr(type(losses)))
    names = sorted(losses)
    for k in names:
        if not isinstance(losses[k], torch.Tensor) or losses[k].numel() != 1:
            raise InputError(f"{model_name}.loss(batch)[{k!r}]", "a scalar tensor", repr(losses[k])[:80])
    summed = [losses[k] for k in names if "loss" in k]
    if not summed:
        raise InputError(f"{model_name}.loss(batch)", "at least one entry whose name contains 'loss'", str(names))
    total = torch.stack([v.float().reshape(()) for v in summed]).sum()
    names = [k for k in names if k != "loss"]
    values = torch.stack([total.detach()] + [losses[k].detach().float().reshape(()) for k in names])
    return total, names, values


class Trainer:
    """One training run on this process (see the module docstring); build it, then :meth:`run`."""

    def __init__(self, experiment: Any, work_dir: str, ctx: D.DistContext, progress: bool = True,
                 init_from: Optional[str] = None):
        self.exp, self.cfg, self.ctx, self.progress = experiment, experiment.train, ctx, progress
        self.dir = ck.WorkDir(work_dir)
        self.config_dict = config_to_dict(experiment)
        seed_everything(self.cfg.seed)
        self.module = experiment.model.build()  # what checkpoints hold; self.model may wrap it
        #: the checkpoint the weights started from ({"path", "sha256", "iteration"}), kept in every checkpoint
        self.init_from: Optional[Dict[str, Any]] = None
        self.init_record: Optional[Dict[str, Any]] = None  # the log record of the loading (fresh runs)
        if init_from is not None:  # before DDP's broadcast of rank 0's weights
            self.init_from = self._init_weights(init_from)
        if experiment.data.loader == "features":  # planner only: the optimiser gets the planner's parameters
            freeze_for_features(self.module)
        switch_to_gt_perception(self.module, experiment.data)  # the GT track: its encoders, the rest frozen
        self.module = self.module.to(ctx.device)
        if not getattr(self.module, "trainable", True) or not hasattr(self.module, "loss"):
            raise ConfigError(f"model {type(self.module).__name__} has nothing to train (no loss); evaluate it "
                              "with `ddeval test` directly")
        self.global_batch = int(experiment.data.batch_size)
        self.local_batch = D.local_batch_size(self.global_batch, ctx.world_size)
        self.lr = D.scaled_lr(self.cfg.lr, self.global_batch, self.cfg.base_batch_size, self.cfg.scale_lr_by_batch)
        self.optimizer = build_optimizer(self.module, self.lr, self.cfg.weight_decay, self.cfg.backbone_lr_mult)
        self.params = trainable_parameters(self.optimizer)
        self.model = D.wrap_model(self.module, ctx, self.cfg.find_unused_parameters)
        seed_everything(self.cfg.seed + ctx.rank)
        schedule = Schedule(self.cfg.iterations, self.cfg.warmup_iters, self.cfg.warmup_ratio, self.cfg.min_lr_ratio)
        self.scheduler = WarmupCosineLR(self.optimizer, self.lr, schedule)
        self.use_amp = bool(self.cfg.amp) and ctx.device.type == "cuda"
        if self.cfg.amp and not self.use_amp and ctx.is_main:
            # info, not a warning: amp is on by default, and every CPU run would warn
            log.info("train.amp=True has no effect on %s: mixed precision runs on CUDA only, so this run trains in "
                     "float32", ctx.device.type)
        self.amp_dtype = torch.float16 if self.cfg.amp_dtype == "float16" else torch.bfloat16
        self.scaler = torch.amp.GradScaler(ctx.device.type, enabled=self.use_amp and self.amp_dtype == torch.float16)
        self.source = build_source(experiment.data, experiment.data.train_split, train=True, seed=self.cfg.seed)
        self.sampler = make_train_sampler(self.source, self.local_batch, ctx.rank, ctx.world_size, self.cfg.seed)
        self.jsonl = JsonlLog(self.dir.log, enabled=ctx.is_main)
        self.iteration, self.streak, self.skipped = 0, 0, 0
        self.last_checkpoint: Optional[str] = None
        self.last_summary: Dict[str, float] = {}

    def _init_weights(self, value: str) -> Dict[str, Any]:
        """Load ``model.init_from`` (stage 1) into the fresh module; log what was new (left at its init)."""
        path = ck.resolve_init_from(value)
        info = ck.load_init_weights(self.module, path)
        missing = info.pop("missing")
        shown = ", ".join(missing[:6]) + (f", ... (+{len(missing) - 6} more)" if len(missing) > 6 else "")
        log.info("model.init_from %s (iteration %s, sha256 %s): %d tensors loaded; %d new, not in it (fresh "
                 "init): %s", path, info["iteration"], info["sha256"][:12], info["loaded"], len(missing),
                 shown or "none")
        info["new_keys"] = len(missing)
        self.init_record = {"event": "init_from", "iter": 0, **info, "missing": missing}
        return info

    # -- checkpoints -----------------------------------------------------------------------------------------
    def state(self, rng: List[Dict[str, Any]]) -> Dict[str, Any]:
        """The checkpoint dict at the current iteration (see :mod:`ddeval.engine.checkpoint`)."""
        return {
            "format": ck.FORMAT, "format_version": ck.FORMAT_VERSION, "iteration": self.iteration,
            "model": self.module.state_dict(), "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(), "scaler": self.scaler.state_dict(), "rng": rng,
            "sampler": self.sampler.state_at(self.iteration), "nonfinite_streak": self.streak,
            "skipped": self.skipped, "world_size": self.ctx.world_size, "global_batch": self.global_batch,
            "config": json.dumps(self.config_dict, sort_keys=True), "anchors": ck.anchor_metadata(self.module),
            "init_from": self.init_from,
            "torch_version": str(torch.__version__), "ddeval_version": __version__, "created": time.time(),
        }

    def save(self) -> str:
        """Write ``iter_<N>.pt`` atomically (rank 0, with every rank's RNG state) and point latest.json at it."""
        rng = D.all_gather_objects(ck.capture_rng_state(), self.ctx)
        path = self.dir.checkpoint(self.iteration)
        if self.ctx.is_main:
            ck.atomic_torch_save(self.state(rng), path)
            self.dir.mark_latest(path, self.iteration)
            self.jsonl.write({"event": "checkpoint", "iter": self.iteration, "path": path})
        D.barrier(self.ctx)
        self.last_checkpoint = path
        return path

    def resume(self, path: str) -> None:
        """Restore everything from a checkpoint written by :meth:`save`."""
        obj = ck.load_checkpoint(path, map_location="cpu")
        ck.check_format(obj, path)
        self._check_config(json.loads(obj["config"]), path)
        ck.load_model_strict(self.module, obj["model"], f"checkpoint {path}")
        self.optimizer.load_state_dict(obj["optimizer"])
        if obj["scaler"] and self.scaler.is_enabled():
            self.scaler.load_state_dict(obj["scaler"])
        self.sampler.load_state_dict(obj["sampler"])
        self._restore_rng(obj["rng"], int(obj["iteration"]))
        self.iteration, self.streak, self.skipped = int(obj["iteration"]), int(obj["nonfinite_streak"]), \
            int(obj.get("skipped", 0))
        self.init_from = obj.get("init_from")  # where the run's weights started; init_from is not applied again
        self.scheduler.last_iter = self.iteration - 1
        dropped = self.jsonl.truncate_after(self.iteration)
        self.jsonl.write({"event": "resume", "iter": self.iteration, "path": path, "dropped_log_records": dropped})
        self.last_checkpoint = path
        log.info("resumed from %s at iteration %d/%d", path, self.iteration, self.cfg.iterations)

    def _restore_rng(self, states: List[Dict[str, Any]], iteration: int) -> None:
        if len(states) == self.ctx.world_size:
            ck.restore_rng_state(states[self.ctx.rank])
        else:
            log.warning("checkpoint was written by %d processes, this run has %d: RNG streams are reseeded "
                        "(the run continues, but not bit-identically)", len(states), self.ctx.world_size)
            seed_everything(self.cfg.seed + self.ctx.rank + 7919 * iteration)

    def _check_config(self, saved: Dict[str, Any], path: str) -> None:
        old, new = flatten_config(saved), flatten_config(self.config_dict)
        changed = sorted(k for k in set(old) | set(new) if old.get(k, "<absent>") != new.get(k, "<absent>"))
        refused = [k for k in changed if k not in RESUME_MAY_CHANGE]
        if refused:
            diffs = "; ".join(f"{k}: {old.get(k, '<absent>')!r} -> {new.get(k, '<absent>')!r}" for k in refused[:8])
            raise ConfigError(f"--resume from {path}: the config differs from the checkpoint's ({diffs}); resume "
                              "with the same config and --set values, or start a new work dir")
        if "train.iterations" in changed:
            log.warning("train.iterations changed on resume (%s -> %s): the cosine schedule from here differs from "
                        "an uninterrupted run", old.get("train.iterations"), new.get("train.iterations"))

    # -- one iteration -----------------------------------------------------------------------------------------
    def autocast(self) -> Any:
        """autocast over the loss on CUDA when AMP is on, else a no-op context."""
        if not self.use_amp:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.ctx.device.type, dtype=self.amp_dtype)

    def step(self, batch: Dict[str, Any]) -> Dict[str, Any]:
        """Run iteration ``self.iteration``; returns {"status": "ok" | "nonfinite" | "overflow", "losses",
        "grad_norm", "lr"}."""
        lrs = self.scheduler.apply(self.iteration)
        self.optimizer.zero_grad(set_to_none=True)
        with self.autocast():
            losses = self._losses(batch)
        total, names, values = total_loss(losses, type(self.module).__name__)
        reduced = D.mean_over_ranks(values, self.ctx).tolist()  # non-finite anywhere -> non-finite everywhere
        logged = dict(zip(["loss"] + names, reduced))
        out: Dict[str, Any] = {"status": "ok", "losses": logged, "grad_norm": float("nan"), "lr": lrs}
        if not all(np.isfinite(reduced)):
            return self._skip(out)  # no backward on any rank: DDP's reducer then expects none
        self.scaler.scale(total).backward()  # DDP all-reduces the gradients here
        self.scaler.unscale_(self.optimizer)
        norm = float(clip_gradients(self.params, self.cfg.grad_clip))
        out["grad_norm"] = norm
        finite = D.all_true(bool(np.isfinite(norm)), self.ctx)  # the gradients agree; the decision must too
        if not finite and not self.scaler.is_enabled():
            return self._skip(out)
        self.scaler.step(self.optimizer)  # an fp16 overflow is skipped by the scaler, which lowers the scale
        self.scaler.update()
        if not finite:
            out["status"] = "overflow"
            self.jsonl.write({"event": "overflow", "iter": self.iteration + 1, "scale": self.scaler.get_scale()})
            return out
        self.streak = 0
        return out

    def _losses(self, batch: Dict[str, Any]) -> Dict[str, torch.Tensor]:
        """``model(batch)`` in training mode (through DDP); DDP's error about parameters without a gradient becomes
        an InputError that names the config switch."""
        try:
            return self.model(batch)
        except RuntimeError as exc:
            if "find_unused_parameters" not in str(exc):
                raise
            raise InputError("train.find_unused_parameters",
                             "True for a model in which some parameters get no gradient on a step", "False",
                             "--set train.find_unused_parameters=True (or use every parameter in every loss)") from exc

    def _skip(self, out: Dict[str, Any]) -> Dict[str, Any]:
        self.optimizer.zero_grad(set_to_none=True)
        self.streak += 1
        self.skipped += 1
        out["status"] = "nonfinite"
        self.jsonl.write({"event": "nonfinite", "iter": self.iteration + 1, "losses": out["losses"],
                          "grad_norm": out["grad_norm"], "streak": self.streak})
        log.warning("iteration %d: non-finite loss or gradient (%s), step skipped (%d in a row)",
                    self.iteration + 1, _fmt(out["losses"]), self.streak)
        if self.streak >= self.cfg.max_nonfinite_steps:
            raise NonFiniteLossError(
                f"{self.streak} steps in a row had a non-finite loss or gradient (last at iteration "
                f"{self.iteration + 1}: {_fmt(out['losses'])}, grad norm {out['grad_norm']}); lower train.lr, set "
                f"train.grad_clip, or check the data; last good checkpoint: {self.last_checkpoint or 'none'}")
        return out

    # -- the loop ----------------------------------------------------------------------------------------------
    def run(self) -> TrainResult:
        """Train from ``self.iteration`` to ``train.iterations``; checkpoint on schedule and at the end."""
        total = self.cfg.iterations
        self.model.train()  # modules' own train() rules apply (frozen stages, BatchNorm kept in eval mode)
        batches = self._batches()
        bar = Progress(total, self.iteration, self.progress and self.ctx.is_main)
        meter, since = Meter(), 0
        try:
            while self.iteration < total:
                t0 = time.perf_counter()
                batch = to_device(next(batches), self.ctx.device)
                data_time = time.perf_counter() - t0
                out = self.step(batch)
                self.iteration += 1
                since += 1
                if out["status"] == "ok":
                    meter.add({**out["losses"], "grad_norm": out["grad_norm"]}, data_time)
                bar.update(out["losses"]["loss"], out["lr"][0])
                due = self.iteration % self.cfg.log_interval == 0 or self.iteration == total
                if due and meter.count:  # an interval of skipped steps only has its "nonfinite" records
                    self._log(meter, since, out["lr"])
                    meter.reset()
                    since = 0
                if self.iteration % self.cfg.checkpoint_interval == 0 or self.iteration == total:
                    self.save()
        finally:
            bar.close()
        return TrainResult(self.dir.root, self.iteration, self.last_checkpoint, self.last_summary, self.skipped,
                           self.last_summary.get("sec_per_iter", 0.0))

    def _batches(self) -> Iterator[Dict[str, Any]]:
        from torch.utils.data import DataLoader

        workers = int(self.exp.data.num_workers)
        # A private generator: creating a DataLoader iterator draws a seed from it, and a draw from the global
        # torch RNG would shift the stream of dropout / GridMask after every --resume (not bit-identical).
        generator = torch.Generator().manual_seed(int(self.cfg.seed))
        loader = DataLoader(self.source.dataset, batch_sampler=self.sampler, collate_fn=self.source.collate,
                            num_workers=workers, persistent_workers=workers > 0, generator=generator)
        self.sampler.load_state_dict({"step": self.iteration})
        while True:
            yield from loader

    def _log(self, meter: Meter, since: int, lrs: List[float]) -> None:
        summary = meter.summary(since)
        self.last_summary = summary
        eta = eta_seconds(summary["sec_per_iter"], self.cfg.iterations - self.iteration)
        record = {"event": "train", "iter": self.iteration, "lr": lrs, "skipped": self.skipped, "eta_sec": eta,
                  **summary}
        self.jsonl.write(record)
        log.info("iter %d/%d %s lr %.3g %.3f s/it eta %s", self.iteration, self.cfg.iterations,
                 _fmt({k: v for k, v in summary.items() if "loss" in k}), lrs[0], summary["sec_per_iter"],
                 time.strftime("%H:%M:%S", time.gmtime(eta)))


def _fmt(values: Dict[str, float]) -> str:
    return " ".join(f"{k} {v:.4g}" for k, v in values.items())


def prepare_work_dir(work_dir: str, resume: bool, overwrite: bool, ctx: D.DistContext) -> Optional[str]:
    """Check and set up the work dir on rank 0; returns the checkpoint to resume from (or None) on every rank.

    Refuses a non-empty work dir unless ``resume`` (continue its latest checkpoint; start fresh when it has none)
    or ``overwrite`` (remove the files of the previous run first).
    """
    answer: Tuple[Optional[str], Optional[str]] = (None, None)
    if ctx.is_main:
        wd = ck.WorkDir(work_dir)
        latest = wd.latest()
        if resume and latest is None and not wd.is_empty():
            log.info("--resume: no checkpoint in %s yet, starting from iteration 0", wd.root)
        if resume:
            answer = (latest, None)
        elif overwrite:
            wd.clear()
        elif not wd.is_empty():
            answer = (None, f"work dir {wd.root} is not empty; pass --resume to continue its run, --overwrite to "
                            "start again, or choose another --work-dir")
        if answer[1] is None:
            os.makedirs(wd.root, exist_ok=True)
    latest, error = D.broadcast_object(answer, ctx)
    if error:
        raise InputError("--work-dir", "an empty or new folder (or --resume / --overwrite)", "existing files", error)
    return latest


def train(experiment: Any, work_dir: str, resume: bool = False, overwrite: bool = False, device: str = "auto",
          progress: bool = True, ctx: Optional[D.DistContext] = None) -> TrainResult:
    """Train ``experiment`` (an :class:`ddeval.experiment.Experiment`) into ``work_dir``.

    Under torchrun the process group is joined here (gloo on CPU, NCCL on CUDA) unless ``ctx`` is given.
    """
    if experiment.data.loader == "features":  # the cache's stage-1 weights (or model.init_from naming them)
        resuming = resume and ck.WorkDir(work_dir).latest() is not None
        init_from = None if resuming else features_init_from(experiment)
    else:  # refuses an unset model.init_from before any file is made
        init_from = ck.init_from_setting(experiment.model)
    own = ctx is None
    ctx = ctx or D.init_distributed(device)
    try:
        with determinism(bool(experiment.train.deterministic)):
            latest = prepare_work_dir(work_dir, resume, overwrite, ctx)
            trainer = Trainer(experiment, work_dir, ctx, progress, init_from=None if latest else init_from)
            if latest:
                trainer.resume(latest)  # checks the config against the checkpoint's first
            else:
                trainer.jsonl.truncate_after(0)
                trainer.jsonl.write({"event": "start", "iter": 0, "world_size": ctx.world_size,
                                     "global_batch": trainer.global_batch, "lr": trainer.lr,
                                     "device": str(ctx.device)})
                if trainer.init_record is not None:
                    trainer.jsonl.write(trainer.init_record)
            cache = check_feature_source(trainer.source, experiment, trainer.module)  # fresh or resumed weights
            if cache is not None:
                trainer.jsonl.write({"event": "feature_cache", "iter": trainer.iteration, **cache})
            if ctx.is_main:
                atomic_write_text(trainer.dir.config_json,
                                  json.dumps(trainer.config_dict, indent=1, sort_keys=True) + "\n")
            result = trainer.run()
            trainer.jsonl.write({"event": "end", "iter": trainer.iteration, "skipped": trainer.skipped})
            return result
    finally:
        if own:
            D.shutdown(ctx)
