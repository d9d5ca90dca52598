"""Key-point generators: 3-D sampling points (lidar frame, metres) from anchors and instance features."""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from .box3d import COS_YAW, SIN_YAW, W, X

BOX_FIX_SCALE = ((0.0, 0.0, 0.0), (0.45, 0.0, 0.0), (-0.45, 0.0, 0.0), (0.0, 0.45, 0.0), (0.0, -0.45, 0.0),
                 (0.0, 0.0, 0.45), (0.0, 0.0, -0.45))
MAP_FIX_HEIGHT = (0.0, 0.5, -0.5, 1.0, -1.0)
MAP_GROUND_HEIGHT = -1.84023


class BoxKeyPointsGenerator(nn.Module):
    """Key points of a box anchor: fixed offsets plus learnable ones, as fractions of the box size.

    Learnable offsets are sigmoid(Linear(D, 3P)(instance_feature)) - 0.5. All offsets are scaled by exp(log size)
    along (x, y, z), rotated by [[cos, -sin], [sin, cos]] with the anchor's raw sin / cos, and moved to the centre.

    Args:
        embed_dims: instance feature width D. num_learnable_pts: P (6 for SparseDrive).
        fix_scale: fixed offsets, (F, 3) fractions of the size (the 7 of SparseDrive by default).
    """

    def __init__(self, embed_dims: int = 256, num_learnable_pts: int = 6,
                 fix_scale: Sequence[Sequence[float]] = BOX_FIX_SCALE):
        super().__init__()
        self.register_buffer("fix_scale", torch.tensor(fix_scale, dtype=torch.float32), persistent=True)
        self.num_learnable_pts = num_learnable_pts
        self.num_pts = len(fix_scale) + num_learnable_pts
        if num_learnable_pts > 0:
            self.learnable_fc = nn.Linear(embed_dims, num_learnable_pts * 3)
            nn.init.xavier_uniform_(self.learnable_fc.weight)
            nn.init.zeros_(self.learnable_fc.bias)

    def forward(self, anchor: torch.Tensor, instance_feature: torch.Tensor) -> torch.Tensor:
        """anchor (B, A, 11), instance_feature (B, A, D) -> key points (B, A, K, 3), lidar frame, metres."""
        size = anchor[..., None, W:W + 3].exp()
        offsets = self.fix_scale.to(anchor) * size
        if self.num_learnable_pts > 0:
            learn = self.learnable_fc(instance_feature).unflatten(-1, (self.num_learnable_pts, 3)).sigmoid() - 0.5
            offsets = torch.cat([offsets, learn * size], dim=-2)
        sin, cos = anchor[..., None, SIN_YAW], anchor[..., None, COS_YAW]
        x = cos * offsets[..., 0] - sin * offsets[..., 1]
        y = sin * offsets[..., 0] + cos * offsets[..., 1]
        return torch.stack([x, y, offsets[..., 2]], dim=-1) + anchor[..., None, X:X + 3]


class PointKeyPointsGenerator(nn.Module):
    """Key points of a polyline anchor: for each of the S points, H heights x P learnable xy offsets (metres).

    The offsets are Linear(D, S * H * P * 2)(instance_feature) with no activation; z = ground_height + height.
    The key-point order is (point, height, learnable), so K = S * H * P (300 for SparseDrive's map head).

    Args:
        embed_dims: D. num_sample: S (20). num_learnable_pts: P (3). fix_height: the H heights, metres.
        ground_height: z of the ground in the lidar frame, metres.
    """

    def __init__(self, embed_dims: int = 256, num_sample: int = 20, num_learnable_pts: int = 3,
                 fix_height: Sequence[float] = MAP_FIX_HEIGHT, ground_height: float = MAP_GROUND_HEIGHT):
        super().__init__()
        if num_learnable_pts < 1:
            raise ValueError(f"num_learnable_pts must be >= 1 for polyline key points, got {num_learnable_pts}")
        self.num_sample, self.num_learnable_pts, self.ground_height = num_sample, num_learnable_pts, ground_height
        self.register_buffer("fix_height", torch.tensor(fix_height, dtype=torch.float32), persistent=False)
        self.num_pts = num_sample * len(fix_height) * num_learnable_pts
        self.learnable_fc = nn.Linear(embed_dims, self.num_pts * 2)
        nn.init.xavier_uniform_(self.learnable_fc.weight)
        nn.init.zeros_(self.learnable_fc.bias)

    def forward(self, anchor: torch.Tensor, instance_feature: torch.Tensor) -> torch.Tensor:
        """anchor (B, A, 2S) flat xy points, instance_feature (B, A, D) -> key points (B, A, K, 3)."""
        b, a = anchor.shape[:2]
        n_h = len(self.fix_height)
        pts = anchor.reshape(b, a, self.num_sample, 1, 1, 2)
        xy = pts + self.learnable_fc(instance_feature).reshape(b, a, self.num_sample, n_h, self.num_learnable_pts, 2)
        z = (self.ground_height + self.fix_height.to(anchor))[:, None].expand(n_h, self.num_learnable_pts)
        z = z.expand_as(xy[..., 0])[..., None]
        return torch.cat([xy, z], dim=-1).flatten(2, 4)
