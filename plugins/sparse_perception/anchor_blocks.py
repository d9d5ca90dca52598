"""Anchor encoders (positional embeddings) and refinement heads for box and polyline anchors."""
from __future__ import annotations

import math
from typing import Optional, Sequence, Tuple, Union

import torch
from torch import nn

from .blocks import Scale, linear_relu_ln
from .box3d import COS_YAW, SIN_YAW, VX, W, X


def _lrl(dims: int, in_loops: int, out_loops: int, input_dims: int) -> nn.Sequential:
    return nn.Sequential(*linear_relu_ln(dims, in_loops, out_loops, input_dims))


class BoxAnchorEncoder(nn.Module):
    """Decoupled box embedding e = cat[pos(X, Y, Z), size(log W, L, H), yaw(sin, cos), vel(VX, VY, VZ)].

    Each part is LRL(d_i, in_loops, out_loops); SparseDrive: dims (128, 32, 32, 64), in_loops 1, out_loops 4,
    so e is 256-d, with no output fc and PyTorch's default init.

    Args:
        embed_dims: (d_pos, d_size, d_yaw, d_vel). vel_dims: velocity components used (3). in_loops, out_loops: LRL.
    """

    def __init__(self, embed_dims: Sequence[int] = (128, 32, 32, 64), vel_dims: int = 3, in_loops: int = 1,
                 out_loops: int = 4):
        super().__init__()
        d_pos, d_size, d_yaw, d_vel = embed_dims
        self.vel_dims = vel_dims
        self.pos_fc = _lrl(d_pos, in_loops, out_loops, 3)
        self.size_fc = _lrl(d_size, in_loops, out_loops, 3)
        self.yaw_fc = _lrl(d_yaw, in_loops, out_loops, 2)
        self.vel_fc = _lrl(d_vel, in_loops, out_loops, vel_dims)
        self.out_dims = sum(embed_dims)

    def forward(self, anchor: torch.Tensor) -> torch.Tensor:
        """anchor (..., 11) -> embedding (..., sum(embed_dims))."""
        return torch.cat([self.pos_fc(anchor[..., X:X + 3]), self.size_fc(anchor[..., W:W + 3]),
                          self.yaw_fc(anchor[..., [SIN_YAW, COS_YAW]]),
                          self.vel_fc(anchor[..., VX:VX + self.vel_dims])], dim=-1)


class PointAnchorEncoder(nn.Module):
    """Polyline embedding: LRL(D, 1, 2, in = 2 * num_sample) on the flat (x, y) point sequence."""

    def __init__(self, embed_dims: int = 256, num_sample: int = 20, coords_dim: int = 2):
        super().__init__()
        self.pos_fc = _lrl(embed_dims, 1, 2, num_sample * coords_dim)

    def forward(self, anchor: torch.Tensor) -> torch.Tensor:
        """anchor (..., 2S) metres, lidar frame -> (..., D)."""
        return self.pos_fc(anchor)


def _cls_branch(embed_dims: int, num_cls: int) -> nn.Sequential:
    """LRL(D, 1, 2) + Linear(D, C) with the bias at prior 0.01 (-log 99)."""
    layers = _lrl(embed_dims, 1, 2, embed_dims)
    head = nn.Linear(embed_dims, num_cls)
    nn.init.constant_(head.bias, -math.log((1 - 0.01) / 0.01))
    return nn.Sequential(*layers, head)


class BoxRefinement(nn.Module):
    """Refine box anchors and predict class and quality logits.

        h = f + e;  delta = Scale(Linear(D, 11)(LRL(D, 2, 2)(h)))
        box[0:8] = anchor[0:8] + delta[0:8]  (x, y, z, log sizes, raw sin / cos; yaw not normalised)
        box[8:]  = anchor[8:] + delta[8:] / time_interval   (velocity, m/s)
        cls = Linear(D, C)(LRL(D, 1, 2)(f))  (instance feature only);  quality = Linear(D, 2)(LRL(D, 1, 2)(h))

    Args:
        embed_dims: D. output_dim: 11. num_cls: C (10). refine_yaw: refine sin / cos too (SparseDrive True).
        with_quality_estimation: predict [centerness, yawness] logits (SparseDrive True).
    """

    def __init__(self, embed_dims: int = 256, output_dim: int = 11, num_cls: int = 10, refine_yaw: bool = True,
                 with_quality_estimation: bool = True):
        super().__init__()
        self.output_dim = output_dim
        self.num_refined = 8 if refine_yaw else 6
        self.layers = nn.Sequential(*linear_relu_ln(embed_dims, 2, 2), nn.Linear(embed_dims, output_dim),
                                    Scale([1.0] * output_dim))
        self.cls_layers = _cls_branch(embed_dims, num_cls)
        self.quality_layers = (nn.Sequential(*linear_relu_ln(embed_dims, 1, 2), nn.Linear(embed_dims, 2))
                               if with_quality_estimation else None)

    def forward(self, instance_feature: torch.Tensor, anchor: torch.Tensor, anchor_embed: torch.Tensor,
                time_interval: Union[torch.Tensor, float] = 1.0
                ) -> Tuple[torch.Tensor, torch.Tensor, Optional[torch.Tensor]]:
        """f, e (B, A, D), anchor (B, A, 11), time_interval (B,) s -> box (B, A, 11), cls (B, A, C), quality."""
        h = instance_feature + anchor_embed
        delta = self.layers(h)
        r = self.num_refined
        parts = [delta[..., :r] + anchor[..., :r]]
        if r < 8:
            parts.append(anchor[..., r:8])
        if self.output_dim > 8:
            dt = torch.as_tensor(time_interval, dtype=delta.dtype, device=delta.device)
            dt = dt.reshape(-1, *([1] * (delta.dim() - 1))) if dt.dim() else dt
            parts.append(delta[..., 8:] / dt + anchor[..., 8:self.output_dim])
        box = torch.cat(parts, dim=-1)
        quality = self.quality_layers(h) if self.quality_layers is not None else None
        return box, self.cls_layers(instance_feature), quality


class PointRefinement(nn.Module):
    """Refine polyline anchors: pts = anchor + Scale(Linear(D, 2S)(LRL(D, 2, 2)(f + e))); cls from f only.

    Args:
        embed_dims: D. num_sample: S (20). coords_dim: 2. num_cls: 3 map classes.
    """

    def __init__(self, embed_dims: int = 256, num_sample: int = 20, coords_dim: int = 2, num_cls: int = 3):
        super().__init__()
        out = num_sample * coords_dim
        self.layers = nn.Sequential(*linear_relu_ln(embed_dims, 2, 2), nn.Linear(embed_dims, out),
                                    Scale([1.0] * out))
        self.cls_layers = _cls_branch(embed_dims, num_cls)

    def forward(self, instance_feature: torch.Tensor, anchor: torch.Tensor, anchor_embed: torch.Tensor,
                time_interval: Union[torch.Tensor, float] = 1.0) -> Tuple[torch.Tensor, torch.Tensor, None]:
        """f, e (B, A, D), anchor (B, A, 2S) metres -> pts (B, A, 2S), cls (B, A, C), None (no quality)."""
        pts = self.layers(instance_feature + anchor_embed) + anchor
        return pts, self.cls_layers(instance_feature), None
