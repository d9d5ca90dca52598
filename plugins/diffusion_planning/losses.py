"""DiffusionDrive's losses (spec/model.md §3.6): positive = the anchor closest to the GT; focal x0.5 (mean) and L1
on per-step displacements x1.0 for every cascade layer; part 1's motion losses and the ego-status L1. The vanilla
diffusion policy ("gaussian" prior: every mode is a noisy copy of the GT) has no positive and no classification
loss: L1 of every mode to the GT.

Trajectories are per-step displacements (m, lidar frame, 0.5 s steps) unless a name says absolute.
"""
from __future__ import annotations

from typing import Any, Dict, Mapping, Sequence, Tuple

import torch

from ddeval_plugins.motion_planning.losses import (PLAN_CLS_WEIGHT, PLAN_REG_WEIGHT, absolute_to_steps, best_mode,
                                                   mode_loss, motion_losses, status_loss)

from .head import DiffusionPlanOutput


def positive_anchor(anchors: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B,) the anchor closest to the GT: argmin_j mean_t(|cumsum(a_j) - cumsum(gt)|_2 mask_t) over the anchors
    (B, K, T, 2) (not the predictions); target (B, T, 2), mask (B, T)."""
    return best_mode(anchors, target, mask)


def diffusion_plan_loss(cls_logits: torch.Tensor, reg_pred: torch.Tensor, positive: torch.Tensor,
                        target: torch.Tensor, mask: torch.Tensor, cls_weight: float = PLAN_CLS_WEIGHT,
                        reg_weight: float = PLAN_REG_WEIGHT) -> Dict[str, torch.Tensor]:
    """One cascade layer: part 1's planning core (`mode_loss`) at the anchor positive: focal (one-hot at
    `positive`, weight any(mask)) mean over B K, x cls_weight; L1 of the positive mode's per-step displacements
    (weight mask) mean over B T 2, x reg_weight.

    Args:
        cls_logits: (B, K). reg_pred: (B, K, T, 2). positive: (B,) long. target: (B, T, 2). mask: (B, T).
    """
    return mode_loss(cls_logits, reg_pred, positive, target, mask, cls_weight, reg_weight)


def every_mode_loss(reg_pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                    reg_weight: float = PLAN_REG_WEIGHT) -> torch.Tensor:
    """The "gaussian" prior's loss of one cascade layer: L1 of every mode's per-step displacements to the GT
    (weight mask) mean over B N T 2, x reg_weight. reg_pred (B, N, T, 2), target (B, T, 2), mask (B, T)."""
    l1 = ((reg_pred - target[:, None]).abs() * mask[:, None, :, None]).sum() / reg_pred.numel()
    return l1 * reg_weight


def diffusion_head_losses(out: DiffusionPlanOutput, indices: Sequence[Any],
                          batch: Mapping[str, Any]) -> Tuple[Dict[str, torch.Tensor], Dict[str, Any]]:
    """`loss_motion_{cls,reg}_{i}` and `loss_plan_status_{i}` per interaction refine, `loss_diff_{cls,reg}_{k}` per
    cascade layer (the "gaussian" prior: `loss_diff_reg_{k}` only, `every_mode_loss`), and the positives they used:
    {"motion_mode": per refine (B, A) (-1: no target), "plan_positive": (B,) the anchor closest to the GT, the same
    for every cascade layer (None with the "gaussian" prior), "timesteps": (B,) the training noise levels}.

    `batch` fields read: agent_fut_offsets / agent_fut_masks (lists of B (G_b, 12, 2) / (G_b, 12)), ego_fut_trajs
    (B, T, 2) absolute, ego_fut_masks (B, T), ego_status (B, 10). `indices`: the det head's last-layer matches.
    """
    mp = out.motion
    losses, motion_modes = motion_losses(mp.motion_classification, mp.motion_prediction, indices, batch)
    for i, st in enumerate(mp.plan_status):
        losses[f"loss_plan_status_{i}"] = status_loss(st, batch["ego_status"])
    target = absolute_to_steps(batch["ego_fut_trajs"].to(out.anchors))
    mask = batch["ego_fut_masks"].to(out.anchors)
    assignment: Dict[str, Any] = {"motion_mode": motion_modes, "plan_positive": None, "timesteps": out.timesteps}
    if out.prior == "gaussian":
        for k, reg in enumerate(out.plan_prediction):
            losses[f"loss_diff_reg_{k}"] = every_mode_loss(reg, target, mask)
        return losses, assignment
    positive = positive_anchor(out.anchors, target, mask)
    for k, (cls, reg) in enumerate(zip(out.plan_classification, out.plan_prediction)):
        for name, v in diffusion_plan_loss(cls, reg, positive, target, mask).items():
            losses[f"loss_diff_{name}_{k}"] = v
    return losses, {**assignment, "plan_positive": positive}
