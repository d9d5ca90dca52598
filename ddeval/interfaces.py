"""The contract between the task side (ddeval) and the method side (plugins): what a model needs and returns.

A model is built from its config (`config.model.build()`, defined by the plugin), so ddeval never imports plugins.
It declares the batch fields it reads (`InputSpec`) and the parts it predicts (`tasks`, recorded as the predictions
file's `meta.tasks`), returns a `PlanOutput` from `forward(batch)` at test time when it plans, per-sample perception
results from `predictions(batch)` when it predicts detection / map, and, when it can be trained, a dict of scalar
losses from `loss(batch)`.

`ddeval test` calls `forward` when "planning" is in `tasks` and `predictions` when any other task is; a
perception-only model (stage 1) sets e.g. `tasks = ("detection", "map")` and its file has no `plan`.

Frames and units (DESIGN.md): current LIDAR_TOP frame, x right, y forward, metres; 0.5 s steps.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Tuple

import torch
from torch import nn

# Batch fields of the image-free loader (`ddeval.data.info_batches`), all torch tensors unless noted:
#   token            list[str] (B,)
#   ego_status       (B, 10) float32   CAN bus: accel (3), rotation rate (3), velocity (3), steering (1); vehicle frame
#   command          (B,) int64        0 right, 1 left, 2 straight (derived from the GT future)
#   gt_ego_fut       (B, 6, 2) float32 absolute lidar-origin waypoints (GT; only planners that declare gt_future)
#   gt_ego_fut_mask  (B, 6) float32
#   ego_hist         (B, 2, 2) float32 lidar-origin positions 1.0 s and 0.5 s ago in the current lidar frame
#   ego_hist_mask    (B, 2) float32
BATCH_FIELDS = ("token", "ego_status", "command", "gt_ego_fut", "gt_ego_fut_mask", "ego_hist", "ego_hist_mask")


@dataclass(frozen=True)
class InputSpec:
    """What a model reads. Recorded in the predictions file's `meta.inputs`."""

    camera: bool = False
    ego_status: bool = False
    command: bool = False
    ego_history: bool = False
    gt_future: bool = False  # only oracles; their numbers are floors, not results

    def to_dict(self) -> Dict[str, object]:
        """The predictions file's `meta.inputs` (docs/predictions.md); the command is the one derived from the GT
        future (x at +3 s beyond +-2 m), as in SparseDrive / DiffusionDrive."""
        out: Dict[str, object] = {k: getattr(self, k) for k in self.__dataclass_fields__}
        out["command_source"] = "gt_future" if self.command else "none"
        return out


@dataclass
class PlanOutput:
    """plan (B, T, 2) absolute waypoints; optional candidates (B, M, T, 2) and their scores (B, M)."""

    plan: torch.Tensor
    candidates: Optional[torch.Tensor] = None
    scores: Optional[torch.Tensor] = None
    extras: Dict[str, torch.Tensor] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.plan.dim() != 3 or self.plan.shape[-1] != 2:
            raise ValueError(f"PlanOutput.plan: expected (B, T, 2), received {tuple(self.plan.shape)}")
        bad = self.candidates is not None and (self.candidates.dim() != 4
                                               or self.candidates.shape[0] != self.plan.shape[0])
        if bad:
            raise ValueError(f"PlanOutput.candidates: expected (B, M, T, 2), received {tuple(self.candidates.shape)}")


class Planner(nn.Module):
    """Base class of every model ddeval trains / tests. Subclasses set `inputs` (and `tasks` when they do more or
    other than planning) and implement `forward` (planning), `predictions` (other tasks), `loss` (if trainable)."""

    inputs: InputSpec = InputSpec()
    #: what the model predicts, a subset of ddeval.eval.predictions.TASKS ("planning", "detection", "map")
    tasks: Tuple[str, ...] = ("planning",)
    horizon: int = 6
    dt: float = 0.5

    def forward(self, batch: Dict[str, object]) -> PlanOutput:  # pragma: no cover - abstract
        raise NotImplementedError

    def predictions(self, batch: Dict[str, object]) -> List[Dict[str, Any]]:
        """Per-sample perception results, one dict per batch sample (batch order), keys among the model's non-planning
        `tasks`, all in the sample's current LIDAR_TOP frame:

        * "detection": {"boxes": (n, 9) [x, y, z, l, w, h, yaw, vx, vy] (geometric centre; index 3 = the extent
          along the heading = nuScenes l, index 4 = nuScenes w; velocity m/s), "scores": (n,), "names": n nuScenes
          detection names}; `ddeval test` converts them to submission boxes in the global frame with the sample's
          poses (`ddeval.metrics.detection.lidar_boxes_to_submission`);
        * "map": list of {"label": "ped_crossing" | "divider" | "boundary", "points": (N, 2), "score": float}.

        Tensors or numpy arrays are both accepted.
        """
        raise TypeError(f"{type(self).__name__} predicts only {list(self.tasks)} (it has no `predictions`)")

    def loss(self, batch: Dict[str, object]) -> Dict[str, torch.Tensor]:
        raise TypeError(f"{type(self).__name__} has nothing to train (it has no loss)")

    def reset(self) -> None:
        """Forget temporal state carried between frames (instance banks, memories). `ddeval test` calls it at the
        start of every scene, so results do not depend on which scenes a process ran before. No-op here."""

    @property
    def trainable(self) -> bool:
        return type(self).loss is not Planner.loss

