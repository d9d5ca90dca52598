"""DiffusionDrive's losses (spec/model.md §3.6): positive = the anchor closest to the GT; focal x0.5 (mean) and L1
on per-step displacements x1.0 for every cascade layer; part 1's motion losses and the ego-status L1. The vanilla
diffusion policy ("gaussian" prior: every mode is a noisy copy of the GT) has no positive and no classification
loss: L1 of every mode to the GT.

Trajectories are per-step displacements (m, lidar frame, 0.5 s steps) unless a name says absolute.
"""
from __future__ import annotations

from typing import Any, Dict, Mapping, Sequence

import torch

from ddeval_plugins.motion_planning.losses import (PLAN_CLS_WEIGHT, PLAN_REG_WEIGHT, PLAN_STATUS_WEIGHT,
                                                   absolute_to_steps, best_mode, gather_mode, motion_loss,
                                                   motion_targets)
from ddeval_plugins.sparse_perception.losses import sigmoid_focal_loss

from .head import DiffusionPlanOutput


def positive_anchor(anchors: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B,) the anchor closest to the GT: argmin_j mean_t(|cumsum(a_j) - cumsum(gt)|_2 mask_t) over the anchors
    (B, K, T, 2) (not the predictions); target (B, T, 2), mask (B, T)."""
    return best_mode(anchors, target, mask)


def diffusion_plan_loss(cls_logits: torch.Tensor, reg_pred: torch.Tensor, positive: torch.Tensor,
                        target: torch.Tensor, mask: torch.Tensor, cls_weight: float = PLAN_CLS_WEIGHT,
                        reg_weight: float = PLAN_REG_WEIGHT) -> Dict[str, torch.Tensor]:
    """One cascade layer: focal (one-hot at `positive`, weight any(mask)) mean over B K, x cls_weight; L1 of the
    positive mode's per-step displacements (weight mask) mean over B T 2, x reg_weight.

    Args:
        cls_logits: (B, K). reg_pred: (B, K, T, 2). positive: (B,) long. target: (B, T, 2). mask: (B, T).
    """
    w = mask.any(-1).to(cls_logits)
    focal = sigmoid_focal_loss(cls_logits, positive, weight=w[:, None]) / cls_logits.numel()
    best = gather_mode(reg_pred, positive)
    l1 = ((best - target).abs() * mask[..., None]).sum() / best.numel()
    return {"cls": focal * cls_weight, "reg": l1 * reg_weight}


def every_mode_loss(reg_pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                    reg_weight: float = PLAN_REG_WEIGHT) -> torch.Tensor:
    """The "gaussian" prior's loss of one cascade layer: L1 of every mode's per-step displacements to the GT
    (weight mask) mean over B N T 2, x reg_weight. reg_pred (B, N, T, 2), target (B, T, 2), mask (B, T)."""
    l1 = ((reg_pred - target[:, None]).abs() * mask[:, None, :, None]).sum() / reg_pred.numel()
    return l1 * reg_weight


def diffusion_head_losses(out: DiffusionPlanOutput, indices: Sequence[Any],
                          batch: Mapping[str, Any]) -> Dict[str, torch.Tensor]:
    """`loss_motion_{cls,reg}_{i}` and `loss_plan_status_{i}` per interaction refine, `loss_diff_{cls,reg}_{k}` per
    cascade layer (the "gaussian" prior: `loss_diff_reg_{k}` only, `every_mode_loss`).

    `batch` fields read: agent_fut_offsets / agent_fut_masks (lists of B (G_b, 12, 2) / (G_b, 12)), ego_fut_trajs
    (B, T, 2) absolute, ego_fut_masks (B, T), ego_status (B, 10). `indices`: the det head's last-layer matches.
    """
    losses: Dict[str, torch.Tensor] = {}
    mp = out.motion
    for i, (mc, mr, st) in enumerate(zip(mp.motion_classification, mp.motion_prediction, mp.plan_status)):
        reg_target, reg_mask, n = motion_targets(mr, indices, batch["agent_fut_offsets"], batch["agent_fut_masks"])
        for name, v in motion_loss(mc, mr, reg_target, reg_mask, n).items():
            losses[f"loss_motion_{name}_{i}"] = v
        losses[f"loss_plan_status_{i}"] = (st[:, 0] - batch["ego_status"].to(st)).abs().mean() * PLAN_STATUS_WEIGHT
    target = absolute_to_steps(batch["ego_fut_trajs"].to(out.anchors))
    mask = batch["ego_fut_masks"].to(out.anchors)
    if out.prior == "gaussian":
        for k, reg in enumerate(out.plan_prediction):
            losses[f"loss_diff_reg_{k}"] = every_mode_loss(reg, target, mask)
        return losses
    positive = positive_anchor(out.anchors, target, mask)
    for k, (cls, reg) in enumerate(zip(out.plan_classification, out.plan_prediction)):
        for name, v in diffusion_plan_loss(cls, reg, positive, target, mask).items():
            losses[f"loss_diff_{name}_{k}"] = v
    return losses
