"""Deformable feature aggregation (DFA) over multi-view, multi-level image features, in pure PyTorch.

Replaces SparseDrive's CUDA op: each key point is projected into every camera, bilinearly sampled on every
FPN level with grid_sample(align_corners=False, padding_mode="zeros") (pixel centres at (i + 0.5) / size,
corners outside the map read 0) and the sample is dropped unless its normalised (u, v) lies in the open
interval (0, 1) on both axes, the CUDA kernel's rule. Weights are a softmax over cameras x levels x points,
separately for each of G channel groups.
"""
from __future__ import annotations

from typing import Optional, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .blocks import linear_relu_ln

RESIDUAL_MODES = ("cat", "add")


def project_points(key_points: torch.Tensor, projection_mat: torch.Tensor, image_wh: torch.Tensor) -> torch.Tensor:
    """Project lidar-frame points into every camera.

    Args:
        key_points: (B, A, K, 3) lidar frame, metres.
        projection_mat: (B, N, 4, 4) lidar -> augmented image pixels (image-aug @ intrinsic @ lidar2cam).
        image_wh: (B, N, 2) image width, height in pixels (704, 256).

    Returns:
        (B, N, A, K, 2) normalised image coordinates (u, v) = pixel / (W, H); depth is clamped to >= 1e-5
        before the division, so points behind a camera land far out of range. Computed in at least float32 with
        autocast off, like the sampling: in fp16 both the homogeneous pixel coordinates (focal x metres, 7e4 for a
        point 80 m out at a 1266 px focal) and the division by a depth clamped to 1e-5 overflow fp16's 65504; an
        infinite sampling location makes grid_sample read NaN, and a zero weight does not cancel a NaN.
    """
    with torch.autocast(device_type=key_points.device.type, enabled=False):
        key_points, projection_mat = at_least_fp32(key_points), at_least_fp32(projection_mat)
        homo = torch.cat([key_points, torch.ones_like(key_points[..., :1])], dim=-1)
        cam = torch.einsum("bnij,bakj->bnaki", projection_mat[..., :3, :], homo)
        uv = cam[..., :2] / cam[..., 2:3].clamp(min=1e-5)
        return uv / at_least_fp32(image_wh)[:, :, None, None, :]


def aggregate(feature_maps: Sequence[torch.Tensor], points_2d: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Weighted sum of bilinear samples over cameras, levels and points, per channel group.

    Args:
        feature_maps: L levels, each (B, N, C, h_l, w_l).
        points_2d: (B, N, A, K, 2) normalised (u, v) from `project_points` (the same on every level).
        weights: (B, A, N, L, K, G) with C divisible by G; group g owns channels g*C/G ... (g+1)*C/G - 1.

    Returns:
        (B, A, C); half-precision inputs are computed in float32 (float64 stays float64) and autocast is off
        inside: the deformable sampling is kept in fp32, as SparseDrive's maintainers advise for its CUDA op.
    """
    with torch.autocast(device_type=points_2d.device.type, enabled=False):  # sampling stays fp32 under --amp
        return _aggregate_fp32([at_least_fp32(f) for f in feature_maps], at_least_fp32(points_2d),
                               at_least_fp32(weights))


def at_least_fp32(t: torch.Tensor) -> torch.Tensor:
    """``t`` as float32 when it is a half type (fp16, bf16); float32 and float64 unchanged."""
    return t.float() if t.dtype in (torch.float16, torch.bfloat16) else t


def _aggregate_fp32(feature_maps: Sequence[torch.Tensor], points_2d: torch.Tensor,
                    weights: torch.Tensor) -> torch.Tensor:
    b, n, a, k, _ = points_2d.shape
    g = weights.shape[-1]
    valid = ((points_2d > 0) & (points_2d < 1)).all(dim=-1)  # (B, N, A, K)
    w = weights * valid.permute(0, 2, 1, 3)[:, :, :, None, :, None].to(weights)
    grid = (points_2d * 2 - 1).flatten(0, 1)  # (B*N, A, K, 2)
    out = None
    for lvl, fm in enumerate(feature_maps):
        c = fm.shape[2]
        sampled = F.grid_sample(fm.flatten(0, 1), grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        sampled = sampled.reshape(b, n, g, c // g, a, k)
        part = torch.einsum("bngcak,bankg->bagc", sampled, w[:, :, :, lvl])
        out = part if out is None else out + part
    return out.flatten(2)


class DeformableFeatureAggregation(nn.Module):
    """DFA block: key points -> per-camera weights -> sampled, fused feature -> output projection -> residual.

    weights = softmax_{cam, level, point}(W_fc(f + e + g_cam)) per group, with the camera embedding
    g_cam = LRL(D, 1, 2, in=12)(projection_mat[:, :, :3].flatten()) when `use_camera_embed`, else W_fc emits
    separate weights per camera from f + e. In training, `attn_drop` drops (camera, point) pairs across all
    levels and groups and scales survivors by 1 / (1 - p), without renormalising.

    Args:
        embed_dims: D. num_groups: G. num_levels: L. num_cams: N.
        kps_generator: module mapping (anchor, instance_feature) -> (B, A, K, 3) key points, with `.num_pts` = K.
        attn_drop: 0.15 for det and map. proj_drop: dropout after output_proj (0).
        use_camera_embed: SparseDrive True. residual_mode: "cat" -> cat[out, f] (B, A, 2D); "add" -> out + f.
    """

    def __init__(self, kps_generator: nn.Module, embed_dims: int = 256, num_groups: int = 8, num_levels: int = 4,
                 num_cams: int = 6, attn_drop: float = 0.15, proj_drop: float = 0.0, use_camera_embed: bool = True,
                 residual_mode: str = "cat"):
        super().__init__()
        if embed_dims % num_groups:
            raise ValueError(f"embed_dims ({embed_dims}) must be divisible by num_groups ({num_groups})")
        if residual_mode not in RESIDUAL_MODES:
            raise ValueError(f"residual_mode must be one of {RESIDUAL_MODES}, got {residual_mode!r}")
        self.embed_dims, self.num_groups, self.num_levels, self.num_cams = embed_dims, num_groups, num_levels, num_cams
        self.attn_drop, self.residual_mode = attn_drop, residual_mode
        self.kps_generator = kps_generator
        self.num_pts = kps_generator.num_pts
        per_cam = num_groups * num_levels * self.num_pts
        self.camera_encoder = nn.Sequential(*linear_relu_ln(embed_dims, 1, 2, 12)) if use_camera_embed else None
        self.weights_fc = nn.Linear(embed_dims, per_cam if use_camera_embed else per_cam * num_cams)
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        self.proj_drop = nn.Dropout(proj_drop)
        self.init_weights()

    def init_weights(self) -> None:
        """The reference's own init, re-applied after a head-wide Xavier pass: zero weights_fc, Xavier output_proj."""
        nn.init.zeros_(self.weights_fc.weight)
        nn.init.zeros_(self.weights_fc.bias)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def get_weights(self, instance_feature: torch.Tensor, anchor_embed: torch.Tensor,
                    projection_mat: Optional[torch.Tensor]) -> torch.Tensor:
        """(B, A, D) x2, (B, N, 4, 4) -> weights (B, A, N, L, K, G), summing to 1 over (N, L, K) per group."""
        b, a = instance_feature.shape[:2]
        feature = instance_feature + anchor_embed
        if self.camera_encoder is not None:
            cam = self.camera_encoder(projection_mat[:, :, :3].reshape(b, self.num_cams, 12))
            feature = feature[:, :, None] + cam[:, None]
        logits = self.weights_fc(feature).reshape(b, a, -1, self.num_groups)
        weights = logits.softmax(dim=-2).reshape(b, a, self.num_cams, self.num_levels, self.num_pts, self.num_groups)
        if self.training and self.attn_drop > 0:
            keep = torch.rand(b, a, self.num_cams, 1, self.num_pts, 1, device=weights.device) > self.attn_drop
            weights = weights * keep.to(weights) / (1 - self.attn_drop)
        return weights

    def forward(self, instance_feature: torch.Tensor, anchor: torch.Tensor, anchor_embed: torch.Tensor,
                feature_maps: Sequence[torch.Tensor], projection_mat: torch.Tensor,
                image_wh: torch.Tensor) -> torch.Tensor:
        """Aggregate image features at the anchors' key points.

        Args:
            instance_feature: (B, A, D). anchor: (B, A, S) in the generator's layout. anchor_embed: (B, A, D).
            feature_maps: L levels (B, N, D, h_l, w_l). projection_mat: (B, N, 4, 4). image_wh: (B, N, 2) pixels.

        Returns:
            (B, A, 2D) for residual_mode "cat", (B, A, D) for "add".
        """
        key_points = self.kps_generator(anchor, instance_feature)
        weights = self.get_weights(instance_feature, anchor_embed, projection_mat)
        points_2d = project_points(key_points, projection_mat, image_wh)
        out = self.proj_drop(self.output_proj(aggregate(feature_maps, points_2d, weights)))
        if self.residual_mode == "cat":
            return torch.cat([out, instance_feature], dim=-1)
        return out + instance_feature
