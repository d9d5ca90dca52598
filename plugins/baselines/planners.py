"""Sensor-free planners (`DrivingModel`s that implement `plan`). Outputs are absolute lidar-origin waypoints in the
current LIDAR_TOP frame (x right, y forward, metres), `horizon` steps of `dt` seconds; batch fields as in
`ddeval.interfaces.BATCH_FIELDS`."""
from __future__ import annotations

from typing import Any, Dict, Mapping

import torch
from torch import nn

from ddeval.interfaces import DrivingModel, InputSpec, PlanOutput

# ego_status layout (SparseDrive): accel (0:3), rotation rate (3:6), velocity (6:9), steering (9), vehicle frame
SPEED, YAW_RATE = 6, 5


def _steps(horizon: int, dt: float, like: torch.Tensor) -> torch.Tensor:
    return torch.arange(1, horizon + 1, dtype=like.dtype, device=like.device) * dt  # (T,) seconds


class ConstantVelocity(DrivingModel):
    """Keep the current velocity: from the CAN bus speed (optionally with its yaw rate, on a circle) or from the
    last 0.5 s of the ego's own past positions."""

    def __init__(self, source: str = "ego_status", use_yaw_rate: bool = False, horizon: int = 6, dt: float = 0.5):
        super().__init__()
        if source not in ("ego_status", "history"):
            raise ValueError(f"source: expected 'ego_status' or 'history', received {source!r}")
        self.source, self.use_yaw_rate, self.horizon, self.dt = source, use_yaw_rate, horizon, dt
        self.inputs = InputSpec(ego_status=source == "ego_status", ego_history=source == "history")

    def plan(self, batch: Mapping[str, Any]) -> PlanOutput:
        """(B, horizon, 2) waypoints from `ego_status` (B, 10) or `ego_hist_trajs` (B, 2, 2) / `ego_hist_masks`."""
        if self.source == "history":
            hist = batch["ego_hist_trajs"]  # (B, 2, 2), last = 0.5 s ago
            velocity = -hist[:, -1] / self.dt * batch["ego_hist_masks"][:, -1:]  # (B, 2); no history -> standing
            t = _steps(self.horizon, self.dt, velocity)
            return PlanOutput(velocity[:, None, :] * t[None, :, None])
        status = batch["ego_status"]
        speed = status[:, SPEED]
        t = _steps(self.horizon, self.dt, status)
        if not self.use_yaw_rate:
            forward = speed[:, None] * t[None]
            return PlanOutput(torch.stack([torch.zeros_like(forward), forward], dim=-1))
        yaw = status[:, YAW_RATE][:, None] * t[None]  # heading change, positive = left (vehicle frame)
        rate = status[:, YAW_RATE][:, None]
        safe = torch.where(rate.abs() > 1e-4, rate, torch.ones_like(rate))
        ahead = torch.where(rate.abs() > 1e-4, speed[:, None] * torch.sin(yaw) / safe, speed[:, None] * t[None])
        left = torch.where(rate.abs() > 1e-4, speed[:, None] * (1 - torch.cos(yaw)) / safe, torch.zeros_like(yaw))
        return PlanOutput(torch.stack([-left, ahead], dim=-1))  # lidar x = -left, y = ahead


class GTOracle(DrivingModel):
    """The ground-truth future itself (steps past the scene end repeat the last known waypoint): a floor, not a
    result; its collision rate is that of the logged drive."""

    inputs = InputSpec(gt_future=True)

    def plan(self, batch: Mapping[str, Any]) -> PlanOutput:
        """(B, 6, 2): `ego_fut_trajs` where `ego_fut_masks` is set, else the last valid waypoint."""
        fut, mask = batch["ego_fut_trajs"], batch["ego_fut_masks"]
        return PlanOutput(fut * mask[..., None] + _last_valid(fut, mask) * (1 - mask[..., None]))


def _last_valid(fut: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, T, 2): the last valid waypoint of each sample (the origin when none is valid), repeated over T."""
    index = (mask * torch.arange(1, mask.shape[1] + 1, device=mask.device)).argmax(dim=1)  # (B,)
    last = fut[torch.arange(len(fut)), index] * (mask.sum(1, keepdim=True) > 0)
    return last[:, None, :].expand_as(fut)


class EgoMLP(DrivingModel):
    """AD-MLP-style planner: an MLP from the ego status and the command (and optionally the ego history) to the 6
    per-step displacements, summed into waypoints; trained with an L1 loss on the valid GT waypoints."""

    def __init__(self, hidden: int = 512, layers: int = 3, use_history: bool = True, horizon: int = 6,
                 dt: float = 0.5):
        super().__init__()
        self.horizon, self.dt, self.use_history = horizon, dt, use_history
        self.inputs = InputSpec(ego_status=True, command=True, ego_history=use_history)
        width = 10 + 3 + (4 if use_history else 0)
        blocks, d = [], width
        for _ in range(layers - 1):
            blocks += [nn.Linear(d, hidden), nn.LayerNorm(hidden), nn.ReLU()]
            d = hidden
        self.mlp = nn.Sequential(*blocks, nn.Linear(d, horizon * 2))

    def _features(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """(B, 13 or 17): ego status, command one-hot, and the masked history flattened."""
        parts = [batch["ego_status"], nn.functional.one_hot(batch["command"], 3).to(batch["ego_status"].dtype)]
        if self.use_history:
            parts.append((batch["ego_hist_trajs"] * batch["ego_hist_masks"][..., None]).flatten(1))
        return torch.cat(parts, dim=1)

    def plan(self, batch: Mapping[str, Any]) -> PlanOutput:
        """(B, horizon, 2): the cumulative sum of the MLP's per-step displacements."""
        steps = self.mlp(self._features(batch)).view(-1, self.horizon, 2)
        return PlanOutput(torch.cumsum(steps, dim=1))

    def loss(self, batch: Mapping[str, Any]) -> Dict[str, torch.Tensor]:
        """{"loss_plan_l1"}: L1 over the valid GT waypoints (`ego_fut_trajs` / `ego_fut_masks`), per coordinate."""
        plan = self.plan(batch).plan
        mask = batch["ego_fut_masks"][..., None]
        l1 = ((plan - batch["ego_fut_trajs"]).abs() * mask).sum() / mask.sum().clamp(min=1.0) / 2
        return {"loss_plan_l1": l1}
