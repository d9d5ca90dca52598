"""Hungarian target assignment for boxes and polylines (scipy linear_sum_assignment on the CPU)."""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

from .box3d import encode_box_target

DET_COST_REG_WEIGHTS = (2.0, 2.0, 2.0, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0)
TRAFFIC_CONE_REG_WEIGHTS = (2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0)
TRAFFIC_CONE = 9


def focal_cost(cls_logits: torch.Tensor, labels: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0,
               eps: float = 1e-12) -> torch.Tensor:
    """Focal classification cost, (P, C) logits x (G,) labels -> (P, G): pos - neg focal terms at the GT class."""
    p = cls_logits.sigmoid()
    neg = -(1 - p + eps).log() * (1 - alpha) * p.pow(gamma)
    pos = -(p + eps).log() * alpha * (1 - p).pow(gamma)
    return pos[:, labels] - neg[:, labels]


def _assign(cost: torch.Tensor) -> Tuple[np.ndarray, np.ndarray]:
    """Hungarian assignment of a (P, G) cost; NaN and -inf become 1e8. Returns (pred_idx, gt_idx)."""
    c = cost.detach().cpu().double().numpy()
    c = np.where(np.isnan(c) | np.isneginf(c), 1e8, c)
    return linear_sum_assignment(c)


def _empty_targets(cls_logits: torch.Tensor, pred: torch.Tensor):
    """All-background targets for a layer: cls (B, P) = C, regression target and weights zeros like ``pred``,
    and an empty list for the per-sample indices."""
    b, p, c = cls_logits.shape
    cls_target = torch.full((b, p), c, dtype=torch.long, device=cls_logits.device)
    indices: List[Optional[Tuple[torch.Tensor, torch.Tensor]]] = []
    return cls_target, pred.new_zeros(pred.shape), pred.new_zeros(pred.shape), indices


class BoxTarget:
    """One-to-one box targets: cost = cls_weight * focal_cost + box_weight * sum_d |pred - gt| w_inst,d w_d.

    w_inst is 1 for finite target entries, replaced per class by `cls_wise_reg_weights` (traffic cone).
    Unmatched predictions get the background class (= C) and zero regression weight.

    Args:
        cls_weight: 2.0. box_weight: 0.25. alpha, gamma, eps: focal cost (0.25, 2, 1e-12).
        reg_weights: the 10 per-dimension cost weights. cls_wise_reg_weights: class -> 10 weights for w_inst.
    """

    def __init__(self, cls_weight: float = 2.0, box_weight: float = 0.25, alpha: float = 0.25, gamma: float = 2.0,
                 eps: float = 1e-12, reg_weights: Sequence[float] = DET_COST_REG_WEIGHTS,
                 cls_wise_reg_weights: Optional[Dict[int, Sequence[float]]] = None):
        self.cls_weight, self.box_weight = cls_weight, box_weight
        self.alpha, self.gamma, self.eps = alpha, gamma, eps
        self.reg_weights = tuple(reg_weights)
        self.cls_wise_reg_weights = ({TRAFFIC_CONE: TRAFFIC_CONE_REG_WEIGHTS} if cls_wise_reg_weights is None
                                     else cls_wise_reg_weights)

    def instance_weights(self, labels: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """(G,) labels, (G, 10) encoded targets -> (G, 10) per-instance regression weights."""
        w = (~target.isnan()).to(target.dtype)
        for cls, cw in self.cls_wise_reg_weights.items():
            w = torch.where((labels == cls)[:, None], w.new_tensor(cw), w)
        return w

    def cost(self, cls_logits: torch.Tensor, box_pred: torch.Tensor, labels: torch.Tensor, target: torch.Tensor,
             inst_w: torch.Tensor) -> torch.Tensor:
        """(P, C), (P, 10), (G,), (G, 10), (G, 10) -> (P, G) matching cost."""
        cls = focal_cost(cls_logits, labels, self.alpha, self.gamma, self.eps) * self.cls_weight
        diff = (box_pred[:, None] - target[None]).abs() * inst_w[None] * box_pred.new_tensor(self.reg_weights)
        return cls + diff.sum(-1) * self.box_weight

    @torch.no_grad()
    def sample(self, cls_logits: torch.Tensor, box_pred: torch.Tensor, gt_labels: Sequence[torch.Tensor],
               gt_boxes: Sequence[torch.Tensor]):
        """Assign targets for one decoder layer.

        Args:
            cls_logits: (B, P, C). box_pred: (B, P, 10) refined states without VZ.
            gt_labels: B tensors (G_b,) long. gt_boxes: B tensors (G_b, 9) [x, y, z, w, l, h, yaw, vx, vy], lidar.

        Returns:
            cls_target (B, P) long (C = background), box_target (B, P, 10) encoded, reg_weights (B, P, 10),
            indices: per sample (pred_idx, gt_idx) long tensors, or None without GT.
        """
        cls_target, box_target, reg_w, indices = _empty_targets(cls_logits, box_pred)
        for i in range(cls_logits.shape[0]):
            if len(gt_labels[i]) == 0:
                indices.append(None)
                continue
            target = encode_box_target(gt_boxes[i].to(box_pred))[:, :box_pred.shape[-1]]
            labels = gt_labels[i].to(cls_logits.device).long()
            inst_w = self.instance_weights(labels, target)
            pi, gi = (torch.as_tensor(x, dtype=torch.long, device=box_pred.device)
                      for x in _assign(self.cost(cls_logits[i], box_pred[i], labels, target, inst_w)))
            cls_target[i, pi], box_target[i, pi], reg_w[i, pi] = labels[gi], target[gi], inst_w[gi]
            indices.append((pi, gi))
        return cls_target, box_target, reg_w, indices


def normalize_polyline(pts: torch.Tensor, roi_size: Tuple[float, float] = (30.0, 60.0)) -> torch.Tensor:
    """Flat (..., 2S) lidar-frame metres -> (p + roi / 2) / (roi + 1e-5), so the ROI maps into (0, 1)."""
    xy = pts.unflatten(-1, (-1, 2))
    roi = xy.new_tensor(roi_size)
    return ((xy + roi / 2) / (roi + 1e-5)).flatten(-2)


def polyline_permutations(pts: torch.Tensor, closed_tol: float = 1e-3, pad: float = 1e5) -> torch.Tensor:
    """The 2 (S - 1) orderings of one GT polyline used for permutation-invariant matching.

    Args:
        pts: (S, 2) points resampled along the arc length.

    Returns:
        (2 (S - 1), S, 2): a closed polyline (first ~ last within `closed_tol`) gets the S - 1 cyclic shifts of
        its distinct points, then those of the reversed ring, each closed again by repeating its first point; an
        open one gets forward and reverse, the other slots filled with `pad`. The order is the reference's.
    """
    s = pts.shape[0]
    out = pts.new_full((2 * (s - 1), s, 2), pad)
    if torch.allclose(pts[0], pts[-1], atol=closed_tol, rtol=1e-5):  # numpy's allclose defaults, as the reference
        ring = pts[:-1]
        for j, base in enumerate((ring, ring.flip(0))):
            for k in range(s - 1):
                shifted = base.roll(k, dims=0)
                out[j * (s - 1) + k] = torch.cat([shifted, shifted[:1]])
    else:
        out[0], out[1] = pts, pts.flip(0)
    return out


class PolylineTarget:
    """One-to-one polyline targets over the GT permutations, on ROI-normalised coordinates.

        cost = cls_weight * focal_cost + reg_weight * min_perm sum smoothL1_beta(pred_n - gt_n) / S

    The target is the matched GT in its best permutation (metres, flat 2S).

    Args:
        num_sample: S (20). roi_size: (30, 60) metres (x, y). cls_weight: 1.0. reg_weight: 10.0. beta: 0.01.
    """

    def __init__(self, num_sample: int = 20, roi_size: Tuple[float, float] = (30.0, 60.0), cls_weight: float = 1.0,
                 reg_weight: float = 10.0, beta: float = 0.01, alpha: float = 0.25, gamma: float = 2.0):
        self.num_sample, self.roi_size = num_sample, roi_size
        self.cls_weight, self.reg_weight, self.beta, self.alpha, self.gamma = cls_weight, reg_weight, beta, alpha, gamma

    def cost(self, cls_logits: torch.Tensor, pts_pred: torch.Tensor, labels: torch.Tensor,
             gt_perms: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """(P, C), (P, 2S) m, (G,), (G, M, 2S) m -> cost (P, G), best permutation index (P, G)."""
        pred = normalize_polyline(pts_pred, self.roi_size)
        gt = normalize_polyline(gt_perms, self.roi_size)
        reg = F.smooth_l1_loss(pred[:, None, None].expand(-1, *gt.shape), gt[None].expand(pred.shape[0], -1, -1, -1),
                               reduction="none", beta=self.beta).sum(-1) / self.num_sample
        reg, perm = reg.min(dim=-1)
        return focal_cost(cls_logits, labels, self.alpha, self.gamma) * self.cls_weight + reg * self.reg_weight, perm

    @torch.no_grad()
    def sample(self, cls_logits: torch.Tensor, pts_pred: torch.Tensor, gt_labels: Sequence[torch.Tensor],
               gt_pts: Sequence[torch.Tensor]):
        """Assign targets for one decoder layer.

        Args:
            cls_logits: (B, P, C). pts_pred: (B, P, 2S) metres.
            gt_labels: B tensors (G_b,). gt_pts: B tensors (G_b, M, S, 2) permuted GT polylines (M = 38), metres.

        Returns:
            cls_target (B, P) long, pts_target (B, P, 2S) metres, weights (B, P, 2S), indices per sample or None.
            The permutation each matched pair's target takes (per sample (n,) long into the M orderings, in the
            order of the indices; None without GT) stays in `self.last_permutations`.
        """
        cls_target, pts_target, weights, indices = _empty_targets(cls_logits, pts_pred)
        self.last_permutations: List[Optional[torch.Tensor]] = []
        for i in range(cls_logits.shape[0]):
            if len(gt_labels[i]) == 0:
                indices.append(None)
                self.last_permutations.append(None)
                continue
            perms = gt_pts[i].to(pts_pred).flatten(-2)
            labels = gt_labels[i].to(cls_logits.device).long()
            cost, best = self.cost(cls_logits[i], pts_pred[i], labels, perms)
            pi, gi = (torch.as_tensor(x, dtype=torch.long, device=pts_pred.device) for x in _assign(cost))
            cls_target[i, pi] = labels[gi]
            pts_target[i, pi] = perms[gi, best[pi, gi]]
            weights[i, pi] = 1.0
            indices.append((pi, gi))
            self.last_permutations.append(best[pi, gi])
        return cls_target, pts_target, weights, indices
