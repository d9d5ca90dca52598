"""Per-op module factories for the SparseDrive detection and map decoders (inputs to `DecoderLayers`)."""
from __future__ import annotations

from typing import Callable, Dict, Sequence

from torch import nn

from .anchor_blocks import BoxRefinement, PointRefinement
from .blocks import AsymmetricFFN, MultiheadAttention
from .deformable import DeformableFeatureAggregation
from .keypoints import BOX_FIX_SCALE, MAP_FIX_HEIGHT, MAP_GROUND_HEIGHT, BoxKeyPointsGenerator, PointKeyPointsGenerator


def _common(embed_dims: int, attn_dims: int, num_heads: int, dropout: float,
            make_dfa: Callable[[], nn.Module]) -> Dict[str, Callable[[], nn.Module]]:
    return {
        "temp_gnn": lambda: MultiheadAttention(attn_dims, num_heads, dropout),
        "gnn": lambda: MultiheadAttention(attn_dims, num_heads, dropout),
        "norm": lambda: nn.LayerNorm(embed_dims),
        "deformable": make_dfa,
        "ffn": lambda: AsymmetricFFN(2 * embed_dims, embed_dims, 4 * embed_dims, dropout),
    }


def det_layer_builders(embed_dims: int = 256, num_groups: int = 8, num_levels: int = 4, num_cams: int = 6,
                       num_classes: int = 10, num_learnable_pts: int = 6,
                       fix_scale: Sequence[Sequence[float]] = BOX_FIX_SCALE, attn_drop: float = 0.15,
                       dropout: float = 0.1, decouple_attn: bool = True) -> Dict[str, Callable[[], nn.Module]]:
    """Detection decoder: 2D-wide (decoupled) attentions, box DFA with "cat" residual, FFN 2D -> 4D -> D,
    box refinement with quality. SparseDrive-S: all defaults."""
    def dfa() -> nn.Module:
        kps = BoxKeyPointsGenerator(embed_dims, num_learnable_pts, fix_scale)
        return DeformableFeatureAggregation(kps, embed_dims, num_groups, num_levels, num_cams, attn_drop)

    builders = _common(embed_dims, embed_dims * (2 if decouple_attn else 1), num_groups, dropout, dfa)
    builders["refine"] = lambda: BoxRefinement(embed_dims, 11, num_classes, True, True)
    return builders


def map_layer_builders(embed_dims: int = 256, num_groups: int = 8, num_levels: int = 4, num_cams: int = 6,
                       num_classes: int = 3, num_sample: int = 20, num_learnable_pts: int = 3,
                       fix_height: Sequence[float] = MAP_FIX_HEIGHT, ground_height: float = MAP_GROUND_HEIGHT,
                       attn_drop: float = 0.15, dropout: float = 0.1) -> Dict[str, Callable[[], nn.Module]]:
    """Map decoder: D-wide attentions (not decoupled), polyline DFA with "cat" residual, point refinement."""
    def dfa() -> nn.Module:
        kps = PointKeyPointsGenerator(embed_dims, num_sample, num_learnable_pts, fix_height, ground_height)
        return DeformableFeatureAggregation(kps, embed_dims, num_groups, num_levels, num_cams, attn_drop)

    builders = _common(embed_dims, embed_dims, num_groups, dropout, dfa)
    builders["refine"] = lambda: PointRefinement(embed_dims, num_sample, 2, num_classes)
    return builders
