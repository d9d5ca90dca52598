"""Dense depth auxiliary branch (training only supervision): 1x1 conv per FPN level and its L1 loss."""
from __future__ import annotations

from typing import List, Optional, Sequence

import torch
from torch import nn

from .losses import mean_over_processes


class DenseDepthNet(nn.Module):
    """Per-pixel depth from the first `num_depth_layers` FPN levels (SparseDrive: 3 levels, strides 4, 8, 16).

        depth = exp(Conv1x1_{D->1}(feat)) * focal / equal_focal

    Args:
        embed_dims: FPN channels. num_depth_layers: levels used. equal_focal: reference focal (100 px).
        max_depth: predictions are clipped to [0, max_depth] metres in the loss. loss_weight: 0.2 in SparseDrive.
    """

    def __init__(self, embed_dims: int = 256, num_depth_layers: int = 3, equal_focal: float = 100.0,
                 max_depth: float = 60.0, loss_weight: float = 0.2):
        super().__init__()
        self.equal_focal, self.max_depth, self.loss_weight = equal_focal, max_depth, loss_weight
        self.depth_layers = nn.ModuleList([nn.Conv2d(embed_dims, 1, 1) for _ in range(num_depth_layers)])

    def forward(self, feature_maps: Sequence[torch.Tensor], focal: Optional[torch.Tensor] = None) -> List[torch.Tensor]:
        """Predict depth maps.

        Args:
            feature_maps: FPN levels (B, N_cam, D, h_l, w_l).
            focal: (B, N_cam) focal length fx x resize, pixels; None uses equal_focal (scale 1).

        Returns:
            One (B * N_cam, 1, h_l, w_l) depth map in metres per used level.
        """
        scale = 1.0 if focal is None else focal.reshape(-1, 1, 1, 1).float() / self.equal_focal
        return [layer(feat.flatten(0, 1).float()).exp() * scale
                for layer, feat in zip(self.depth_layers, feature_maps)]

    def loss(self, depth_preds: Sequence[torch.Tensor], gt_depths: Sequence[torch.Tensor]) -> torch.Tensor:
        """Sum over levels of sum|clip(pred, 0, max) - gt| over gt > 0 and finite pred, / max(1, n * levels) * w.

        n is the valid-pixel count of the level, averaged over processes under torch.distributed (the reference
        divides by each GPU's own count), so W processes train like one with the whole batch.

        Args:
            depth_preds: from `forward`, (B * N_cam, 1, h_l, w_l).
            gt_depths: (B, N_cam, h_l, w_l) or (B * N_cam, h_l, w_l) metres, -1 (or <= 0) where no lidar point.
        """
        total = depth_preds[0].new_zeros(())
        for pred, gt in zip(depth_preds, gt_depths):
            pred, gt = pred.float().reshape(-1), gt.float().reshape(-1)
            keep = (gt > 0) & ~torch.isnan(pred)
            err = (pred[keep].clamp(0.0, self.max_depth) - gt[keep]).abs().sum()
            count = mean_over_processes(keep.sum())
            total = total + err / max(1.0, count * len(depth_preds)) * self.loss_weight
        return total
