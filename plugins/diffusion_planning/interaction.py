"""Part 1's interaction stage as DiffusionDrive keeps it: the refine without SparseDrive's plan cls / reg (its plan
queries become the navigation queries) and an instance queue that keeps the frame's ego query for the decoder.

Frames and shapes as in `ddeval_plugins.motion_planning` (lidar frame, metres, per-step displacements).
"""
from __future__ import annotations

from typing import Optional, Sequence, Tuple

import torch
from torch import nn


from ddeval_plugins.motion_planning.layers import MOTION_OPS, STATUS_DIMS, _cls, _mlp, motion_layer_builders
from ddeval_plugins.sparse_perception.decoder_layers import DecoderLayers


class MotionStatusRefinement(nn.Module):
    """The motion cls / reg and ego-status branches of SparseDrive's refine, without its plan branches.

    Called by `MotionPlanningHead.forward` like part 1's refine; it returns None for the plan outputs (the plan
    query it is given, the reference's navigation queries, reaches the diffusion decoder as
    `MotionPlanOutput.plan_query`).
    """

    def __init__(self, embed_dims: int = 256, fut_ts: int = 12, fut_mode: int = 6):
        super().__init__()
        self.fut_ts, self.fut_mode = fut_ts, fut_mode
        self.motion_cls_branch = _cls(embed_dims)
        self.motion_reg_branch = _mlp(embed_dims, fut_ts * 2)
        self.plan_status_branch = _mlp(embed_dims, STATUS_DIMS)

    def forward(self, motion_query: torch.Tensor, plan_query: torch.Tensor, ego_feature: torch.Tensor,
                ego_anchor_embed: torch.Tensor) -> Tuple[Optional[torch.Tensor], ...]:
        """motion_query (B, A, K, D), plan_query (B, 1, 3 K_e, D), ego feature / embed (B, 1, D) ->
        motion_cls (B, A, K), motion_reg (B, A, K, T, 2), None, None, status (B, 1, 10)."""
        b, a = motion_query.shape[:2]
        motion_cls = self.motion_cls_branch(motion_query).squeeze(-1)
        motion_reg = self.motion_reg_branch(motion_query).reshape(b, a, self.fut_mode, self.fut_ts, 2)
        return motion_cls, motion_reg, None, None, self.plan_status_branch(ego_feature + ego_anchor_embed)


def build_interact_layers(operation_order: Sequence[str], embed_dims: int = 256, num_heads: int = 8,
                          dropout: float = 0.1, fut_ts: int = 12, fut_mode: int = 6) -> DecoderLayers:
    """Part 1's interaction layers (same builders, Xavier init) ending in `MotionStatusRefinement`."""
    builders = motion_layer_builders(embed_dims=embed_dims, num_heads=num_heads, dropout=dropout, fut_ts=fut_ts,
                                     fut_mode=fut_mode)
    builders["refine"] = lambda: MotionStatusRefinement(embed_dims, fut_ts, fut_mode)
    return DecoderLayers(operation_order, builders, "motion_plan_head.interact_layers", MOTION_OPS)
