"""The contract between the task side (ddeval) and the method side (plugins): what a model needs and returns.

A model is built from its config (`config.model.build()`, defined by the plugin), so ddeval never imports plugins.
It declares the batch fields it reads (`InputSpec`), returns a `PlanOutput` from `forward(batch)` at test time
and, when it can be trained, a dict of scalar losses from `loss(batch)`.

Frames and units (DESIGN.md): current LIDAR_TOP frame, x right, y forward, metres; 0.5 s steps.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Optional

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
    """Base class of every planner. Subclasses set `inputs` and implement `forward` (and `loss` if trainable)."""

    inputs: InputSpec = InputSpec()
    horizon: int = 6
    dt: float = 0.5

    def forward(self, batch: Dict[str, object]) -> PlanOutput:  # pragma: no cover - abstract
        raise NotImplementedError

    def loss(self, batch: Dict[str, object]) -> Dict[str, torch.Tensor]:
        raise TypeError(f"{type(self).__name__} has nothing to train (it has no loss)")

    @property
    def trainable(self) -> bool:
        return type(self).loss is not Planner.loss

