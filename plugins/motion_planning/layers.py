"""Interaction layers of the motion planner (operation order, per-op modules) and its refinement module."""
from __future__ import annotations

import math
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import torch
from torch import nn

from ddeval_plugins.sparse_perception.blocks import AsymmetricFFN, MultiheadAttention, linear_relu_ln
from ddeval_plugins.sparse_perception.decoder_layers import DecoderLayers

MOTION_OPS = ("temp_gnn", "gnn", "cross_gnn", "norm", "ffn", "refine")
#: Status vector size (accel 3, rotation rate 3, velocity 3, steering 1; spec §0.5).
STATUS_DIMS = 10


def motion_operation_order(num_layers: int = 3) -> List[str]:
    """SparseDrive's order: [temp_gnn, gnn, norm, cross_gnn, norm, ffn, norm] x num_layers, then one refine."""
    return ["temp_gnn", "gnn", "norm", "cross_gnn", "norm", "ffn", "norm"] * num_layers + ["refine"]


def _mlp(embed_dims: int, out_dims: int) -> nn.Sequential:
    """Linear, ReLU, Linear, ReLU, Linear(out_dims) (indices 0, 2, 4 hold the weights, as the reference)."""
    return nn.Sequential(nn.Linear(embed_dims, embed_dims), nn.ReLU(), nn.Linear(embed_dims, embed_dims), nn.ReLU(),
                         nn.Linear(embed_dims, out_dims))


def _cls(embed_dims: int) -> nn.Sequential:
    """LRL(D, 1, 2) + Linear(D, 1), bias at prior 0.01."""
    head = nn.Linear(embed_dims, 1)
    nn.init.constant_(head.bias, -math.log((1 - 0.01) / 0.01))
    return nn.Sequential(*linear_relu_ln(embed_dims, 1, 2), head)


class MotionPlanningRefinement(nn.Module):
    """Motion / plan classification and per-step-displacement regression, and the ego status.

    Args:
        embed_dims: D. fut_ts: agent steps (12). fut_mode: agent modes (6). ego_fut_ts: ego steps (6).
        ego_fut_mode: ego modes per command (6).
    """

    def __init__(self, embed_dims: int = 256, fut_ts: int = 12, fut_mode: int = 6, ego_fut_ts: int = 6,
                 ego_fut_mode: int = 6):
        super().__init__()
        self.fut_ts, self.fut_mode, self.ego_fut_ts, self.ego_fut_mode = fut_ts, fut_mode, ego_fut_ts, ego_fut_mode
        self.motion_cls_branch = _cls(embed_dims)
        self.motion_reg_branch = _mlp(embed_dims, fut_ts * 2)
        self.plan_cls_branch = _cls(embed_dims)
        self.plan_reg_branch = _mlp(embed_dims, ego_fut_ts * 2)
        self.plan_status_branch = _mlp(embed_dims, STATUS_DIMS)

    def forward(self, motion_query: torch.Tensor, plan_query: torch.Tensor, ego_feature: torch.Tensor,
                ego_anchor_embed: torch.Tensor) -> Tuple[torch.Tensor, ...]:
        """motion_query (B, A, K, D), plan_query (B, 1, 3 K_e, D), ego feature / embed (B, 1, D) ->
        motion_cls (B, A, K), motion_reg (B, A, K, 12, 2), plan_cls (B, 1, 3 K_e), plan_reg (B, 1, 3 K_e, 6, 2),
        status (B, 1, 10). Regressions are per-step displacements in the lidar frame (m)."""
        b, a = motion_query.shape[:2]
        motion_cls = self.motion_cls_branch(motion_query).squeeze(-1)
        motion_reg = self.motion_reg_branch(motion_query).reshape(b, a, self.fut_mode, self.fut_ts, 2)
        plan_cls = self.plan_cls_branch(plan_query).squeeze(-1)
        plan_reg = self.plan_reg_branch(plan_query).reshape(b, 1, -1, self.ego_fut_ts, 2)
        status = self.plan_status_branch(ego_feature + ego_anchor_embed)
        return motion_cls, motion_reg, plan_cls, plan_reg, status


def motion_layer_builders(embed_dims: int = 256, num_heads: int = 8, dropout: float = 0.1, fut_ts: int = 12,
                          fut_mode: int = 6, ego_fut_ts: int = 6,
                          ego_fut_mode: int = 6) -> Dict[str, Callable[[], nn.Module]]:
    """temp_gnn / gnn: decoupled 2D-wide attention; cross_gnn: D-wide attention to the map; FFN D -> 2D -> D."""
    return {
        "temp_gnn": lambda: MultiheadAttention(2 * embed_dims, num_heads, dropout),
        "gnn": lambda: MultiheadAttention(2 * embed_dims, num_heads, dropout),
        "cross_gnn": lambda: MultiheadAttention(embed_dims, num_heads, dropout),
        "norm": lambda: nn.LayerNorm(embed_dims),
        "ffn": lambda: AsymmetricFFN(embed_dims, embed_dims, 2 * embed_dims, dropout),
        "refine": lambda: MotionPlanningRefinement(embed_dims, fut_ts, fut_mode, ego_fut_ts, ego_fut_mode),
    }


def build_motion_layers(operation_order: Optional[Sequence[str]] = None, **kwargs) -> DecoderLayers:
    """The validated layer list `layers.{i}` of `operation_order` (default `motion_operation_order()`), with
    Xavier init on the interaction layers, as the reference; kwargs go to `motion_layer_builders`."""
    order = motion_operation_order() if operation_order is None else list(operation_order)
    return DecoderLayers(order, motion_layer_builders(**kwargs), "motion_plan_head.operation_order", MOTION_OPS)
