"""The cascade diffusion decoder's modules (spec/model.md §3.5): trajectory encoder, timestep embedding, trajectory
pooler (stage 1's deformable aggregation at the waypoints), modulation, refinement, and the validated op order.

Frames: trajectories are per-step ego displacements (..., T, 2) in the current LIDAR_TOP frame (x right, y forward),
metres, 0.5 s per step; key points are cumulative positions at fixed heights. Module names follow the reference
checkpoint (`head.motion_plan_head.{plan_pos_encoder, time_mlp, diff_layers.*}`).
"""
from __future__ import annotations

import math
from typing import Callable, Dict, List, Sequence

import torch
from torch import nn

from ddeval.errors import InputError
from ddeval_plugins.motion_planning.layers import _cls, _mlp
from ddeval_plugins.sparse_perception.blocks import AsymmetricFFN, MultiheadAttention, linear_relu_ln
from ddeval_plugins.sparse_perception.deformable import DeformableFeatureAggregation
from ddeval_plugins.sparse_perception.keypoints import MAP_FIX_HEIGHT, MAP_GROUND_HEIGHT

#: Sine-embedding width per waypoint of the trajectory encoder (64 for y, then 64 for x), whatever D is.
WAYPOINT_EMBED_DIMS = 128
DIFF_OPS = ("traj_pooler", "self_attn", "norm", "agent_cross_gnn", "map_cross_gnn", "anchor_cross_gnn", "ffn",
            "modulation", "diff_refine")


def diffusion_operation_order(num_layers: int = 2, map_cross_attention: bool = False) -> List[str]:
    """One cascade layer is [traj_pooler, self_attn, norm, agent_cross_gnn, norm, (map_cross_gnn, norm,)
    anchor_cross_gnn, norm, ffn, norm, modulation, diff_refine]; `num_layers` of them with separate parameters.
    The released code has no map cross-attention; with it, it comes right after the agent cross-attention."""
    layer = ["traj_pooler", "self_attn", "norm", "agent_cross_gnn", "norm"]
    layer += ["map_cross_gnn", "norm"] if map_cross_attention else []
    layer += ["anchor_cross_gnn", "norm", "ffn", "norm", "modulation", "diff_refine"]
    return layer * num_layers


def validate_diffusion_order(order: Sequence[str], where: str = "diff_operation_order") -> List[str]:
    """`order` as a list; InputError on an unknown op, or unless every cascade layer starts with `traj_pooler` and
    ends with `diff_refine` (the pooler of layer k + 1 samples at layer k's prediction)."""
    order = list(order)
    for i, op in enumerate(order):
        if op not in DIFF_OPS:
            raise InputError(f"{where}[{i}]", f"one of {', '.join(DIFF_OPS)}", repr(op),
                             "fix the op name; unknown ops are never skipped")
    if not order or order[0] != "traj_pooler" or order[-1] != "diff_refine":
        raise InputError(where, "cascade layers that start with 'traj_pooler' and end with 'diff_refine'",
                         repr(order[:1] + order[-1:]))
    for i in range(len(order) - 1):
        if order[i] == "diff_refine" and order[i + 1] != "traj_pooler":
            raise InputError(f"{where}[{i + 1}]", "'traj_pooler' after every 'diff_refine'", repr(order[i + 1]))
    return order


class SinusoidalTimeEmbedding(nn.Module):
    """Timestep t (B,) -> (B, dims) = cat[sin(t f), cos(t f)], f_i = exp(-i ln(10^4) / (dims / 2 - 1)), i < dims / 2."""

    def __init__(self, dims: int = 256):
        super().__init__()
        if dims % 2 or dims < 4:
            raise ValueError(f"time embedding dims must be even and >= 4, got {dims}")
        self.dims = dims

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dims // 2
        i = torch.arange(half, device=t.device, dtype=torch.float32)
        freq = torch.exp(-i * (math.log(10000.0) / (half - 1)))
        a = t.float()[:, None] * freq[None]
        return torch.cat([a.sin(), a.cos()], dim=-1)


def time_mlp(embed_dims: int = 256) -> nn.Sequential:
    """SinusoidalTimeEmbedding(D) -> Linear(D, 4D) -> Mish -> Linear(4D, D) (the reference's `time_mlp`)."""
    return nn.Sequential(SinusoidalTimeEmbedding(embed_dims), nn.Linear(embed_dims, 4 * embed_dims), nn.Mish(),
                         nn.Linear(4 * embed_dims, embed_dims))


def plan_pos_encoder(embed_dims: int = 256, steps: int = 6) -> nn.Sequential:
    """[Linear(T x 128, D), ReLU, LN] + Linear(D, D) on the flattened sine embeddings of the T waypoints."""
    return nn.Sequential(*linear_relu_ln(embed_dims, 1, 1, steps * WAYPOINT_EMBED_DIMS),
                         nn.Linear(embed_dims, embed_dims))


class TrajectoryKeyPoints(nn.Module):
    """Key points of a trajectory: its T cumulative waypoints, each at H heights above the ground, no learnt offsets.

    K = T x H, waypoint-major ([wp 0 at every height, wp 1, ...]); z = ground_height + height. No parameters and
    no persistent buffers (the reference's pooler has none).

    Args:
        steps: T. fix_height: the H heights, metres. ground_height: z of the ground in the lidar frame, metres.
    """

    def __init__(self, steps: int = 6, fix_height: Sequence[float] = MAP_FIX_HEIGHT,
                 ground_height: float = MAP_GROUND_HEIGHT):
        super().__init__()
        self.steps = steps
        self.register_buffer("z", ground_height + torch.tensor(list(fix_height), dtype=torch.float32),
                             persistent=False)
        self.num_pts = steps * len(fix_height)

    def forward(self, anchor: torch.Tensor, instance_feature: torch.Tensor) -> torch.Tensor:
        """anchor (B, N, 2T) flattened per-step displacements (instance_feature unused) -> (B, N, T H, 3)."""
        b, n = anchor.shape[:2]
        xy = anchor.reshape(b, n, self.steps, 1, 2).cumsum(dim=2).expand(-1, -1, -1, len(self.z), -1)
        z = self.z.to(anchor)[:, None].expand(b, n, self.steps, -1, 1)
        return torch.cat([xy, z], dim=-1).flatten(2, 3)


def trajectory_pooler(embed_dims: int = 256, num_groups: int = 8, num_levels: int = 4, num_cams: int = 6,
                      steps: int = 6, fix_height: Sequence[float] = MAP_FIX_HEIGHT,
                      ground_height: float = MAP_GROUND_HEIGHT) -> DeformableFeatureAggregation:
    """Stage 1's DFA over the PV features at the trajectory's key points: camera embedding, softmax over
    cam x level x point per group, no attention dropout, residual add (h + output_proj(aggregate))."""
    kps = TrajectoryKeyPoints(steps, fix_height, ground_height)
    return DeformableFeatureAggregation(kps, embed_dims, num_groups, num_levels, num_cams, attn_drop=0.0,
                                        residual_mode="add")


class ModulationLayer(nn.Module):
    """Timestep modulation: [scale, shift] = Linear(D, 2D)(Mish(time_embed)); h * (1 + scale) + shift."""

    def __init__(self, embed_dims: int = 256):
        super().__init__()
        self.scale_shift_mlp = nn.Sequential(nn.Mish(), nn.Linear(embed_dims, 2 * embed_dims))

    def forward(self, h: torch.Tensor, time_embed: torch.Tensor) -> torch.Tensor:
        """h (B, N, D), time_embed (B, D) -> (B, N, D)."""
        scale, shift = self.scale_shift_mlp(time_embed)[:, None].chunk(2, dim=-1)
        return h * (1 + scale) + shift


class DiffusionRefinement(nn.Module):
    """Per-mode confidence and trajectory: cls = Linear(D, 1)(LRL(D, 1, 2)(h)) (bias prior 0.01), reg = MLP(h) ->
    T per-step displacements in metres, regressed directly (no residual on the noisy input)."""

    def __init__(self, embed_dims: int = 256, steps: int = 6):
        super().__init__()
        self.steps = steps
        self.plan_cls_branch = _cls(embed_dims)
        self.plan_reg_branch = _mlp(embed_dims, steps * 2)

    def forward(self, h: torch.Tensor):
        """h (B, N, D) -> cls (B, N) logits, reg (B, N, T, 2) per-step displacements (m, lidar frame)."""
        return self.plan_cls_branch(h).squeeze(-1), self.plan_reg_branch(h).unflatten(-1, (self.steps, 2))


def diffusion_layer_builders(embed_dims: int = 256, num_heads: int = 8, dropout: float = 0.1, num_groups: int = 8,
                             num_levels: int = 4, num_cams: int = 6,
                             steps: int = 6) -> Dict[str, Callable[[], nn.Module]]:
    """The op factories: D-wide attentions (self, map, navigation), the decoupled 2D-wide agent attention (it shares
    the head's fc_before / fc_after), FFN D -> 2D -> D, LayerNorm, pooler, modulation, refinement."""
    return {
        "traj_pooler": lambda: trajectory_pooler(embed_dims, num_groups, num_levels, num_cams, steps),
        "self_attn": lambda: MultiheadAttention(embed_dims, num_heads, dropout),
        "agent_cross_gnn": lambda: MultiheadAttention(2 * embed_dims, num_heads, dropout),
        "map_cross_gnn": lambda: MultiheadAttention(embed_dims, num_heads, dropout),
        "anchor_cross_gnn": lambda: MultiheadAttention(embed_dims, num_heads, dropout),
        "norm": lambda: nn.LayerNorm(embed_dims),
        "ffn": lambda: AsymmetricFFN(embed_dims, embed_dims, 2 * embed_dims, dropout),
        "modulation": lambda: ModulationLayer(embed_dims),
        "diff_refine": lambda: DiffusionRefinement(embed_dims, steps),
    }


class DiffusionLayers(nn.ModuleList):
    """One module per op of a validated diffusion order (`diff_layers.{i}`), PyTorch's default init plus each
    module's own (the attention's Xavier in-projection, the pooler's zero weights_fc, the cls bias prior): the
    released code does not Xavier-initialise these layers."""

    def __init__(self, operation_order: Sequence[str], builders: Dict[str, Callable[[], nn.Module]]):
        self.operation_order = validate_diffusion_order(operation_order)
        super().__init__([builders[op]() for op in self.operation_order])

    @property
    def num_cascade(self) -> int:
        """Cascade layers (one prediction each)."""
        return self.operation_order.count("diff_refine")
