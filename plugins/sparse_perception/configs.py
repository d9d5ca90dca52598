"""Config dataclass of the stage-1 sparse perception model; `build()` makes a `SparsePerception`.

Defaults are SparseDrive-S stage 1 (spec/model.md §1): ResNet-50, FPN 256, 6 decoder layers, 900 det anchors
(600 temporal), 100 map anchors (0 temporal), depth on 3 levels with weight 0.2, GridMask p = 0.7.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from ddeval.anchors.io import expected_shape, load_anchors
from ddeval.config import in_range, non_negative, positive

from .depth import DenseDepthNet
from .head import build_det_head, build_map_head
from .keypoints import MAP_FIX_HEIGHT
from .model import SparsePerception
from .neck import FPN, GridMask
from .resnet import ResNet, load_torchvision_weights

#: Default box size of generated det anchors (length along the heading, width, height; metres) and height (z).
_INIT_BOX_SIZE = (4.0, 1.8, 1.6)
_INIT_BOX_Z = -1.0


def init_det_anchors(k: int, range_m: float = 50.0, seed: int = 0) -> np.ndarray:
    """K box anchors (K, 11) without a k-means file: centres on a jittered square grid over [-range, range]^2
    (lidar frame), z = -1 m, car-like log sizes, yaw 0 (sin 0, cos 1), zero velocity. For tiny / test runs."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(k)))
    g = (np.arange(side) + 0.5) / side * 2 * range_m - range_m
    xy = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)[:k]
    xy = xy + rng.uniform(-0.5, 0.5, xy.shape) * (2 * range_m / side)
    out = np.zeros((k, 11), np.float64)
    out[:, :2], out[:, 2] = xy, _INIT_BOX_Z
    out[:, 3:6] = np.log(_INIT_BOX_SIZE)
    out[:, 7] = 1.0
    return out


def init_map_anchors(k: int, num_sample: int = 20, roi_size: Tuple[float, float] = (30.0, 60.0),
                     seed: int = 0) -> np.ndarray:
    """K straight polyline anchors (K, S, 2), metres, lidar frame, inside the map ROI: random centres, random
    directions, 10 m long. For tiny / test runs without a k-means file."""
    rng = np.random.default_rng(seed)
    half = np.asarray(roi_size, np.float64) / 2
    centre = rng.uniform(-half * 0.8, half * 0.8, (k, 2))
    ang = rng.uniform(0, np.pi, k)
    d = np.stack([np.cos(ang), np.sin(ang)], -1)
    t = np.linspace(-5.0, 5.0, num_sample)
    return np.clip(centre[:, None] + t[None, :, None] * d[:, None], -half, half)


def _anchors(path: Optional[str], kind: str, k: int, make: Any) -> Tuple[np.ndarray, Dict[str, Any]]:
    if path is None:
        return make(), {"kind": kind, "k": k, "source": "generated (no anchor file)"}
    af = load_anchors(path, expect_kind=kind, expect_shape=expected_shape(kind, k))
    meta = {key: af.meta.get(key) for key in ("kind", "k", "shape", "source", "source_sha256", "seed", "frame")
            if key in af.meta}
    return af.anchors, {**meta, "kind": kind, "k": k, "path": af.path}


@dataclass(frozen=True)
class SparsePerceptionConfig:
    """Stage-1 model settings.

    Backbone: `depth` (18 / 34 / 50), `pretrained` torchvision ImageNet file (None: random init), `with_cp`,
    `frozen_stages` (-1: none, as SparseDrive), `norm_eval` (BatchNorm kept in eval mode while training; SparseDrive:
    False, i.e. per-process batch statistics).
    `embed_dims` D (FPN and heads), `num_groups` of the DFA, `num_levels` (FPN outputs), `num_cams`.
    Decoders: `num_decoder` layers, `num_single_frame_decoder`, `dropout`, `attn_drop` (DFA).
    Det: `num_det_anchors` K, `det_anchors` (.npz / .npy path, kind "det", shape (K, 11); None: grid init),
    `num_det_temp_instances`, `det_encoder_dims` (sum = D), `det_learnable_pts`, `num_det_classes`,
    `det_num_output` (decoded boxes). Map: `num_map_anchors`, `map_anchors` (kind "map", shape (K, 20, 2); None:
    random lines), `num_map_temp_instances` (0 in stage 1), `map_learnable_pts`, `map_fix_height`,
    `num_map_classes`, `map_roi_size`. Depth: `with_depth`, `num_depth_layers`, `depth_loss_weight`.
    `grid_mask_prob` (0 or less: no GridMask). `anchor_seed` seeds the generated anchors.
    """

    depth: int = 50
    pretrained: Optional[str] = None
    with_cp: bool = True
    frozen_stages: int = -1
    norm_eval: bool = False
    embed_dims: int = 256
    num_groups: int = 8
    num_levels: int = 4
    num_cams: int = 6
    num_decoder: int = 6
    num_single_frame_decoder: int = 1
    dropout: float = 0.1
    attn_drop: float = 0.15
    num_det_anchors: int = 900
    det_anchors: Optional[str] = None
    num_det_temp_instances: int = 600
    det_encoder_dims: Tuple[int, int, int, int] = (128, 32, 32, 64)
    det_learnable_pts: int = 6
    num_det_classes: int = 10
    det_num_output: int = 300
    num_map_anchors: int = 100
    map_anchors: Optional[str] = None
    num_map_temp_instances: int = 0
    map_num_sample: int = 20
    map_learnable_pts: int = 3
    map_fix_height: Tuple[float, ...] = MAP_FIX_HEIGHT
    num_map_classes: int = 3
    map_roi_size: Tuple[float, float] = (30.0, 60.0)
    with_depth: bool = True
    num_depth_layers: int = 3
    depth_loss_weight: float = 0.2
    grid_mask_prob: float = 0.7
    anchor_seed: int = 0

    def validate(self) -> List[str]:
        """Out-of-range values ("field: expected ..., found ...", see :func:`ddeval.config.validate_config`)."""
        problems = positive(self, "embed_dims", "num_groups", "num_levels", "num_cams", "num_decoder",
                            "num_det_anchors", "num_det_classes", "det_num_output", "num_map_anchors",
                            "map_num_sample", "num_map_classes", "num_depth_layers")
        problems += non_negative(self, "num_single_frame_decoder", "num_det_temp_instances", "num_map_temp_instances",
                                 "det_learnable_pts", "map_learnable_pts", "depth_loss_weight", "anchor_seed")
        problems += in_range(self, "dropout", 0.0, 1.0) + in_range(self, "attn_drop", 0.0, 1.0)
        if self.depth not in (18, 34, 50):
            problems.append(f"depth: expected one of 18, 34, 50, found {self.depth!r}")
        if sum(self.det_encoder_dims) != self.embed_dims:
            problems.append(f"det_encoder_dims: expected dims summing to embed_dims {self.embed_dims}, found "
                            f"{tuple(self.det_encoder_dims)}")
        for name, cap in (("num_single_frame_decoder", "num_decoder"), ("num_det_temp_instances", "num_det_anchors"),
                          ("det_num_output", "num_det_anchors")):
            if getattr(self, name) > getattr(self, cap):
                problems.append(f"{name}: expected at most {cap} ({getattr(self, cap)}), found {getattr(self, name)}")
        return problems

    def build(self) -> SparsePerception:
        det_anchors, det_meta = _anchors(self.det_anchors, "det", self.num_det_anchors,
                                         lambda: init_det_anchors(self.num_det_anchors, seed=self.anchor_seed))
        map_anchors, map_meta = _anchors(self.map_anchors, "map", self.num_map_anchors,
                                         lambda: init_map_anchors(self.num_map_anchors, self.map_num_sample,
                                                                  self.map_roi_size, self.anchor_seed))
        if map_anchors.shape[1] != self.map_num_sample:
            raise ValueError(f"map anchors have {map_anchors.shape[1]} points, map_num_sample is {self.map_num_sample}")
        backbone = ResNet(self.depth, (0, 1, 2, 3), frozen_stages=self.frozen_stages, norm_eval=self.norm_eval,
                          with_cp=self.with_cp)
        if self.pretrained:
            load_torchvision_weights(backbone, self.pretrained)
        neck = FPN(backbone.out_channels, self.embed_dims, num_outs=self.num_levels)
        common = dict(embed_dims=self.embed_dims, num_decoder=self.num_decoder,
                      num_single_frame_decoder=self.num_single_frame_decoder, num_groups=self.num_groups,
                      num_levels=self.num_levels, num_cams=self.num_cams, attn_drop=self.attn_drop,
                      dropout=self.dropout)
        det = build_det_head(det_anchors, num_temp_instances=self.num_det_temp_instances,
                             num_classes=self.num_det_classes, encoder_dims=self.det_encoder_dims,
                             num_learnable_pts=self.det_learnable_pts, num_output=self.det_num_output, **common)
        mp = build_map_head(map_anchors, num_temp_instances=self.num_map_temp_instances,
                            num_classes=self.num_map_classes, num_sample=self.map_num_sample,
                            num_learnable_pts=self.map_learnable_pts, fix_height=self.map_fix_height,
                            roi_size=self.map_roi_size, num_output=self.num_map_anchors, **common)
        depth = (DenseDepthNet(self.embed_dims, self.num_depth_layers, loss_weight=self.depth_loss_weight)
                 if self.with_depth else None)
        grid = GridMask(self.grid_mask_prob) if self.grid_mask_prob > 0 else None
        return SparsePerception(backbone, neck, det, mp, depth, grid, {"det": det_meta, "map": map_meta})
