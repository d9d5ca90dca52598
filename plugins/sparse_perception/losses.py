"""Detection and map losses with SparseDrive's weights and reductions (sum / num_pos)."""
from __future__ import annotations

from typing import Dict, Optional, Sequence, Tuple

import torch
import torch.distributed as dist
import torch.nn.functional as F

from .box3d import COS_YAW, SIN_YAW, X
from .targets import normalize_polyline

DET_LOSS_REG_WEIGHTS = (2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
BARRIER = 5
_EPS = torch.finfo(torch.float32).eps  # mmdet's avg_factor guard: sum / (avg_factor + eps)


def mean_over_processes(count: torch.Tensor) -> float:
    """The mean of a scalar count over the processes of torch.distributed (the count itself in one process).

    Dividing each process's summed loss by this mean makes the averaged gradients those of one process with the
    whole batch: sum_k(sum_k / mean) / W = sum / total.
    """
    n = count.detach().float().clone()
    if dist.is_available() and dist.is_initialized():
        dist.all_reduce(n)
        n = n / dist.get_world_size()
    return float(n)


def num_positives(matched: torch.Tensor) -> float:
    """max(mean over processes of the matched count, 1); `matched` is a bool mask of matched predictions."""
    return max(mean_over_processes(matched.sum()), 1.0)


def sigmoid_focal_loss(logits: torch.Tensor, labels: torch.Tensor, alpha: float = 0.25,
                       gamma: float = 2.0, weight: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Summed sigmoid focal loss; (M, C) logits, (M,) labels in [0, C] where C = background (all-zero target);
    optional `weight` (M, 1) or (M, C) multiplies each element before the sum (mmdet's per-sample weight)."""
    target = F.one_hot(labels, logits.shape[-1] + 1)[:, :-1].to(logits)
    p = logits.sigmoid()
    pt = (1 - p) * target + p * (1 - target)
    focal = (alpha * target + (1 - alpha) * (1 - target)) * pt.pow(gamma)
    loss = F.binary_cross_entropy_with_logits(logits, target, reduction="none") * focal
    return (loss if weight is None else loss * weight.to(loss)).sum()


def gaussian_focal_loss(prob: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, gamma: float = 4.0,
                        eps: float = 1e-12) -> torch.Tensor:
    """Summed Gaussian focal loss (mmdet) on probabilities: positives where target == 1, else (1 - t)^gamma."""
    pos = -(prob + eps).log() * (1 - prob).pow(alpha) * target.eq(1).to(prob)
    neg = -(1 - prob + eps).log() * prob.pow(alpha) * (1 - target).pow(gamma)
    return (pos + neg).sum()


def _positive_mask(cls_logits: torch.Tensor, reg_target: torch.Tensor, threshold: float) -> Tuple[torch.Tensor, float]:
    """Matched predictions (target not all zero), num_pos over them, then those above the score threshold."""
    matched = ~(reg_target == 0).all(dim=-1)
    num_pos = num_positives(matched)
    if threshold > 0:
        matched = matched & (cls_logits.max(dim=-1).values.sigmoid() > threshold)
    return matched, num_pos


def detection_loss(cls_logits: torch.Tensor, box_pred: torch.Tensor, quality: Optional[torch.Tensor],
                   cls_target: torch.Tensor, box_target: torch.Tensor, reg_weights: torch.Tensor,
                   cls_weight: float = 2.0, box_weight: float = 0.25,
                   dim_weights: Sequence[float] = DET_LOSS_REG_WEIGHTS, cls_threshold_to_reg: float = 0.05,
                   reverse_classes: Sequence[int] = (BARRIER,)) -> Dict[str, torch.Tensor]:
    """Losses of one detection decoder layer.

    cls: focal x 2.0; box: L1 (w_inst x dim_weights) x 0.25; cns: BCE-logits(q0, exp(-|xyz_pred - xyz_gt|));
    yns: Gaussian focal(sigmoid(q1), 1[cos_sim(sin/cos gt, pred) > 0]); all sum / num_pos. The regression
    losses use matched predictions whose max class score exceeds the threshold; for `reverse_classes` the target
    sin / cos is negated where it points against the prediction.

    Args:
        cls_logits: (B, P, C). box_pred: (B, P, >=10) refined states. quality: (B, P, 2) or None.
        cls_target, box_target, reg_weights: from `BoxTarget.sample`, (B, P), (B, P, 10), (B, P, 10).

    Returns:
        {"cls", "box"[, "cns", "yns"]} scalar losses.
    """
    box_pred = box_pred[..., :box_target.shape[-1]]
    mask, num_pos = _positive_mask(cls_logits, box_target, cls_threshold_to_reg)
    out = {"cls": sigmoid_focal_loss(cls_logits.flatten(0, 1), cls_target.flatten()) * cls_weight / (num_pos + _EPS)}
    pred, target = box_pred[mask], box_target[mask]
    weight = (reg_weights * reg_weights.new_tensor(dim_weights))[mask]
    target = torch.where(target.isnan(), torch.zeros_like(target), target)
    yaw = [SIN_YAW, COS_YAW]
    flip = (F.cosine_similarity(target[:, yaw], pred[:, yaw], dim=-1) < 0) & torch.isin(
        cls_target[mask], cls_target.new_tensor(list(reverse_classes)))
    target = torch.cat([target[:, :SIN_YAW], torch.where(flip[:, None], -target[:, yaw], target[:, yaw]),
                        target[:, COS_YAW + 1:]], dim=-1)
    out["box"] = ((pred - target).abs() * weight).sum() * box_weight / (num_pos + _EPS)
    if quality is not None:
        q = quality[mask]
        cns_target = torch.exp(-(target[:, X:X + 3] - pred[:, X:X + 3]).norm(dim=-1))
        out["cns"] = F.binary_cross_entropy_with_logits(q[:, 0], cns_target, reduction="sum") / (num_pos + _EPS)
        yns_target = (F.cosine_similarity(target[:, yaw], pred[:, yaw], dim=-1) > 0).to(q)
        out["yns"] = gaussian_focal_loss(q[:, 1].sigmoid(), yns_target) / (num_pos + _EPS)
    return out


def map_loss(cls_logits: torch.Tensor, pts_pred: torch.Tensor, cls_target: torch.Tensor, pts_target: torch.Tensor,
             weights: torch.Tensor, cls_weight: float = 1.0, line_weight: float = 10.0, beta: float = 0.01,
             roi_size: Tuple[float, float] = (30.0, 60.0), cls_threshold_to_reg: float = 0.05
             ) -> Dict[str, torch.Tensor]:
    """Losses of one map decoder layer: focal x 1.0, and smooth-L1 (beta 0.01) on ROI-normalised points
    / S points x 10; both sum / num_pos, the line loss over matched predictions above the score threshold.

    Args:
        cls_logits: (B, P, C). pts_pred: (B, P, 2S) metres. cls_target, pts_target, weights: `PolylineTarget.sample`.
    """
    mask, num_pos = _positive_mask(cls_logits, pts_target, cls_threshold_to_reg)
    out = {"cls": sigmoid_focal_loss(cls_logits.flatten(0, 1), cls_target.flatten()) * cls_weight / (num_pos + _EPS)}
    pred = normalize_polyline(pts_pred[mask], roi_size)
    target = normalize_polyline(pts_target[mask], roi_size)
    line = (F.smooth_l1_loss(pred, target, reduction="none", beta=beta) * weights[mask]).sum() / (num_pos + _EPS)
    out["line"] = line / (pts_pred.shape[-1] // 2) * line_weight
    return out
