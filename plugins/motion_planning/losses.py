"""Motion and planning targets (best mode by masked cumulative distance) and losses with SparseDrive's weights.

Trajectories are per-step displacements (m, lidar frame, 0.5 s steps) unless a name says cumulative.
"""
from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import torch

from ddeval_plugins.sparse_perception.losses import _EPS, mean_over_processes, sigmoid_focal_loss

MOTION_CLS_WEIGHT, MOTION_REG_WEIGHT = 0.2, 0.2
PLAN_CLS_WEIGHT, PLAN_REG_WEIGHT, PLAN_STATUS_WEIGHT = 0.5, 1.0, 1.0


def best_mode(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """argmin over modes of mean_t(|cumsum(pred) - cumsum(target)|_2 * mask_t).

    Args:
        pred: (..., K, T, 2). target: (..., T, 2). mask: (..., T). Returns (...,) long.
    """
    dist = torch.linalg.norm(target.cumsum(-2)[..., None, :, :] - pred.cumsum(-2), dim=-1)
    return (dist * mask[..., None, :]).mean(-1).argmin(-1)


def gather_mode(pred: torch.Tensor, mode: torch.Tensor) -> torch.Tensor:
    """(..., K, T, 2) at mode (...,) -> (..., T, 2)."""
    idx = mode[..., None, None, None].expand(*mode.shape, 1, *pred.shape[-2:])
    return pred.gather(-3, idx).squeeze(-3)


def absolute_to_steps(traj: torch.Tensor) -> torch.Tensor:
    """Absolute waypoints (..., T, 2) from the origin -> per-step displacements (first = the first waypoint)."""
    return torch.diff(traj, dim=-2, prepend=torch.zeros_like(traj[..., :1, :]))


def motion_targets(reg_pred: torch.Tensor, indices: Sequence[Optional[Tuple[torch.Tensor, torch.Tensor]]],
                   gt_steps: Sequence[torch.Tensor], gt_masks: Sequence[torch.Tensor]):
    """Agent targets through the detection head's last-layer Hungarian indices.

    Args:
        reg_pred: (B, A, K, T, 2). indices: per sample (pred_idx, gt_idx) or None (no GT).
        gt_steps: B tensors (G_b, T, 2) per-step GT displacements. gt_masks: B tensors (G_b, T).

    Returns:
        reg_target (B, A, T, 2), reg_weight (B, A, T) (0 for unmatched detections), num_matched (int).
    """
    b, a, _, t, _ = reg_pred.shape
    target, weight = reg_pred.new_zeros(b, a, t, 2), reg_pred.new_zeros(b, a, t)
    num = 0
    for i, idx in enumerate(indices):
        if idx is None or len(gt_steps[i]) == 0:
            continue
        pi, gi = idx
        target[i, pi] = gt_steps[i].to(target)[gi, :t]
        weight[i, pi] = gt_masks[i].to(weight)[gi, :t]
        num += len(pi)
    return target, weight, num


def motion_loss(cls_logits: torch.Tensor, reg_pred: torch.Tensor, reg_target: torch.Tensor,
                reg_weight: torch.Tensor, num_matched: int, cls_weight: float = MOTION_CLS_WEIGHT,
                reg_loss_weight: float = MOTION_REG_WEIGHT) -> Dict[str, torch.Tensor]:
    """Focal on the best mode (weight = any valid step) and L1 on the best mode's cumulative positions (weight =
    step mask), each sum / num_pos, num_pos = max(mean over processes of the matched count, 1).

    Args:
        cls_logits: (B, A, K). reg_pred: (B, A, K, T, 2). reg_target, reg_weight, num_matched: `motion_targets`.
    """
    num_pos = max(mean_over_processes(torch.tensor(float(num_matched))), 1.0)
    mode = best_mode(reg_pred, reg_target, reg_weight)
    w = reg_weight.any(-1)
    cls = sigmoid_focal_loss(cls_logits.flatten(0, 1), mode.flatten(), weight=w.flatten()[:, None])
    best = gather_mode(reg_pred, mode)
    reg = ((best.cumsum(-2) - reg_target.cumsum(-2)).abs() * reg_weight[..., None]).sum()
    return {"cls": cls / (num_pos + _EPS) * cls_weight, "reg": reg / (num_pos + _EPS) * reg_loss_weight}


def select_command(plan: torch.Tensor, command: torch.Tensor, modes: int) -> torch.Tensor:
    """(B, 1, 3 K, ...) ordered by command -> (B, K, ...) of each sample's command (B,) long."""
    b = plan.shape[0]
    rows = plan.reshape(b, 3, modes, *plan.shape[3:])
    return rows[torch.arange(b, device=plan.device), command.to(plan.device).long()]


def planning_loss(cls_logits: torch.Tensor, reg_pred: torch.Tensor, status: torch.Tensor, gt_traj: torch.Tensor,
                  gt_mask: torch.Tensor, command: torch.Tensor, ego_status: torch.Tensor,
                  cls_weight: float = PLAN_CLS_WEIGHT, reg_loss_weight: float = PLAN_REG_WEIGHT,
                  status_weight: float = PLAN_STATUS_WEIGHT) -> Dict[str, torch.Tensor]:
    """Planning losses on the GT command's K modes.

    cls: focal on the best mode, weight any(mask), mean over B K; reg: L1 on the best mode's per-step
    displacements, weight = mask, mean over B T 2; status: L1 mean over B 10.

    Args:
        cls_logits: (B, 1, 3 K). reg_pred: (B, 1, 3 K, T, 2). status: (B, 1, 10).
        gt_traj: (B, T, 2) absolute GT waypoints (lidar origin). gt_mask: (B, T). command: (B,) 0 right, 1 left,
            2 straight. ego_status: (B, 10).
    """
    k = cls_logits.shape[-1] // 3
    cls, reg = select_command(cls_logits, command, k), select_command(reg_pred, command, k)
    target = absolute_to_steps(gt_traj.to(reg))
    mask = gt_mask.to(reg)
    mode = best_mode(reg, target, mask)
    w = mask.any(-1).to(cls)
    focal = sigmoid_focal_loss(cls, mode, weight=w[:, None]) / cls.numel()
    best = gather_mode(reg, mode)
    l1 = ((best - target).abs() * mask[..., None]).sum() / best.numel()
    st = (status[:, 0] - ego_status.to(status)).abs().mean()
    return {"cls": focal * cls_weight, "reg": l1 * reg_loss_weight, "status": st * status_weight}


def head_losses(motion_cls: List[torch.Tensor], motion_reg: List[torch.Tensor], plan_cls: List[torch.Tensor],
                plan_reg: List[torch.Tensor], plan_status: List[torch.Tensor], indices: Sequence[Any],
                batch: Mapping[str, Any]) -> Dict[str, torch.Tensor]:
    """Every refine's losses: `loss_motion_{cls,reg}_{i}` and `loss_plan_{cls,reg,status}_{i}`.

    `batch` fields read: agent_fut_offsets / agent_fut_masks (lists of B (G_b, 12, 2) / (G_b, 12)), ego_fut_trajs
    (B, 6, 2) absolute, ego_fut_masks (B, 6), command (B,), ego_status (B, 10).
    """
    out: Dict[str, torch.Tensor] = {}
    for i, (mc, mr, pc, pr, ps) in enumerate(zip(motion_cls, motion_reg, plan_cls, plan_reg, plan_status)):
        target, weight, n = motion_targets(mr, indices, batch["agent_fut_offsets"], batch["agent_fut_masks"])
        for name, v in motion_loss(mc, mr, target, weight, n).items():
            out[f"loss_motion_{name}_{i}"] = v
        parts = planning_loss(pc, pr, ps, batch["ego_fut_trajs"], batch["ego_fut_masks"], batch["command"],
                              batch["ego_status"])
        for name, v in parts.items():
            out[f"loss_plan_{name}_{i}"] = v
    return out
