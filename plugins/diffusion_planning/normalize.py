"""DiffusionDrive's normaliser of ego per-step displacements into the diffusion's [-1, 1] box (spec/model.md §3.3)."""
from __future__ import annotations

import torch
from torch import nn

#: Lateral (x) half range of one 0.5 s step, metres: x / 3 is clamped to [-1, 1].
X_SCALE = 3.0
#: Forward (y) range of one step: (y + 0.5) / 8.1 is clamped to [0, 1], i.e. y in [-0.5, 7.6] m.
Y_OFFSET, Y_SCALE = 0.5, 8.1


class TrajectoryNormalizer(nn.Module):
    """Per-step ego displacements (..., 2) in metres (lidar frame, x right, y forward) <-> normalised units.

    normalise: x / 3 clamped to [-1, 1]; ((y + 0.5) / 8.1) clamped to [0, 1], then * 2 - 1.
    denormalise: x = 3 x_n; y = (y_n + 1) / 2 * 8.1 - 0.5 (no clamp: the caller clamps the noisy sample).

    The constants are non-persistent buffers: they follow the module's device and dtype, and the state dict keeps
    exactly the reference's keys (the reference holds them as plain numbers).
    """

    def __init__(self, x_scale: float = X_SCALE, y_offset: float = Y_OFFSET, y_scale: float = Y_SCALE):
        super().__init__()
        self.register_buffer("scale", torch.tensor([x_scale, y_scale / 2]), persistent=False)
        self.register_buffer("offset", torch.tensor([0.0, y_scale / 2 - y_offset]), persistent=False)

    def normalize(self, steps: torch.Tensor) -> torch.Tensor:
        """(..., 2) metres -> (..., 2) in [-1, 1] (x clamped to [-1, 1], y to [0, 1] before the * 2 - 1)."""
        return ((steps - self.offset.to(steps)) / self.scale.to(steps)).clamp(-1.0, 1.0)

    def denormalize(self, normalized: torch.Tensor) -> torch.Tensor:
        """(..., 2) normalised -> (..., 2) metres."""
        return normalized * self.scale.to(normalized) + self.offset.to(normalized)
