"""The truncated diffusion schedule on diffusers' `DDIMScheduler` (spec/model.md §3.4, §3.7): the training noise
and the two inference schedules, "reference" (the released code) and "ddim" (a genuine truncated DDIM).

All arithmetic of the schedule is diffusers' (`add_noise`, `step`); this module only chooses the timesteps.
Samples are in normalised units (`normalize.TrajectoryNormalizer`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
import torch
from diffusers.schedulers.scheduling_ddim import DDIMScheduler

from ddeval.errors import InputError

NUM_TRAIN_TIMESTEPS = 1000
SCHEDULES = ("reference", "ddim")


def build_scheduler() -> DDIMScheduler:
    """The reference's scheduler: 1000 steps, scaled-linear betas 1e-4 .. 0.02, x0 ("sample") prediction, x0
    clipped to [-1, 1], alpha-bar = 1 past t = 0, no step offset; eta = 0 at every step."""
    return DDIMScheduler(num_train_timesteps=NUM_TRAIN_TIMESTEPS, beta_schedule="scaled_linear",
                         prediction_type="sample", clip_sample=True, clip_sample_range=1.0, set_alpha_to_one=True,
                         steps_offset=0)


@dataclass(frozen=True)
class InferenceSchedule:
    """The denoising calls of one inference.

    Attributes:
        name: "reference" or "ddim". start_t: noise level of the start sample (anchors + noise at t).
        labels: the timestep each decoder call is told, in call order.
        targets: the noise level each call's DDIM step lands at (-1: clean, alpha-bar = 1).
        raw_output: the output is the last call's raw regression ("reference") instead of the final sample.
    """

    name: str
    start_t: int
    labels: Tuple[int, ...]
    targets: Tuple[int, ...]
    raw_output: bool


def _reachable(jump: int) -> bool:
    """diffusers' DDIM step lands at t - 1000 // num_inference_steps: is `jump` one of those strides?"""
    return 1 <= jump <= NUM_TRAIN_TIMESTEPS and NUM_TRAIN_TIMESTEPS // (NUM_TRAIN_TIMESTEPS // jump) == jump


def inference_schedule(name: str, steps: int = 2, t_start: int = 8, t_trunc: int = 40) -> InferenceSchedule:
    """The calls of schedule `name` with `steps` decoder calls from noise level `t_start`.

    * "reference" (the released code): labels round(arange(steps) * t_trunc / steps) reversed ([20, 0] for 2
      steps of 40), each DDIM step lands one level below its label (`set_timesteps(1000)`: t - 1), whatever the
      actual noise; the output is the last call's raw regression.
    * "ddim": labels = the actual noise levels, evenly spaced from t_start down to -1 (clean):
      round((t_start + 1) (steps - i) / steps) - 1 ([8, 3] for 2 steps, [8, 5, 2] for 3, [8] for 1); each step
      lands at the next label, the last at -1, where the DDIM sample equals the clipped x0; that is the output.
    """
    if name not in SCHEDULES:
        raise InputError("diffusion schedule", f"one of {', '.join(SCHEDULES)}", repr(name))
    if steps < 1 or not 0 <= t_start < NUM_TRAIN_TIMESTEPS:
        raise InputError("diffusion schedule", f"steps >= 1 and 0 <= t_start < {NUM_TRAIN_TIMESTEPS}",
                         f"steps {steps}, t_start {t_start}")
    if name == "reference":
        labels = tuple(int(v) for v in np.round(np.arange(steps) * (t_trunc / steps))[::-1])
        return InferenceSchedule(name, t_start, labels, tuple(t - 1 for t in labels), True)
    if steps > t_start + 1:
        raise InputError("ddim schedule steps", f"at most t_start + 1 = {t_start + 1} (one call per noise level)",
                         str(steps), "lower steps or raise t_start")
    grid = np.round((t_start + 1) * np.arange(steps, -1, -1) / steps).astype(int) - 1
    labels, targets = tuple(int(v) for v in grid[:-1]), tuple(int(v) for v in grid[1:])
    bad = [(t, p) for t, p in zip(labels, targets) if not _reachable(t - p)]
    if bad:
        raise InputError("ddim schedule", "steps whose jumps are DDIM strides (1000 // n for some n)",
                         f"jumps {[t - p for t, p in bad]} from labels {[t for t, _ in bad]}",
                         "choose steps dividing t_start + 1")
    return InferenceSchedule(name, t_start, labels, targets, False)


class TruncatedDiffusion:
    """diffusers' DDIMScheduler with the truncation of DiffusionDrive (no state besides the scheduler's own)."""

    def __init__(self) -> None:
        self.scheduler = build_scheduler()

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """sqrt(alpha-bar_t) x0 + sqrt(1 - alpha-bar_t) noise; x0, noise (B, ...), t (B,) int (diffusers)."""
        return self.scheduler.add_noise(x0, noise.to(x0), t.to(x0.device).long())

    def step(self, x0: torch.Tensor, t: int, sample: torch.Tensor, target: int) -> torch.Tensor:
        """One deterministic DDIM step (eta 0) of `sample` labelled `t` with predicted x0 to noise level `target`
        (< t; -1 = clean), by diffusers' `step` with `set_timesteps(1000 // (t - target))`."""
        if not _reachable(t - target):
            raise InputError("DDIM step", "a jump 1000 // n for some n", f"{t} -> {target}")
        self.scheduler.set_timesteps(NUM_TRAIN_TIMESTEPS // (t - target))
        return self.scheduler.step(x0, t, sample).prev_sample


def training_timesteps(batch: int, t_trunc: int, device: torch.device,
                       generator: Optional[torch.Generator] = None) -> torch.Tensor:
    """One t per sample, uniform over {0, ..., t_trunc - 1} (B,) long (the released code: t_trunc = 40)."""
    return torch.randint(0, t_trunc, (batch,), generator=generator).to(device)
