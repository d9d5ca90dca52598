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
                reg_loss_weight: float = MOTION_REG_WEIGHT) -> Tuple[Dict[str, torch.Tensor], torch.Tensor]:
    """Focal on the best mode (weight = any valid step) and L1 on the best mode's cumulative positions (weight =
    step mask), each sum / num_pos, num_pos = max(mean over processes of the matched count, 1).

    Args:
        cls_logits: (B, A, K). reg_pred: (B, A, K, T, 2). reg_target, reg_weight, num_matched: `motion_targets`.

    Returns:
        {"cls", "reg"} and the positive mode of every detection slot (B, A) long (-1 where it has no target).
    """
    num_pos = max(mean_over_processes(torch.tensor(float(num_matched))), 1.0)
    mode = best_mode(reg_pred, reg_target, reg_weight)
    w = reg_weight.any(-1)
    cls = sigmoid_focal_loss(cls_logits.flatten(0, 1), mode.flatten(), weight=w.flatten()[:, None])
    best = gather_mode(reg_pred, mode)
    reg = ((best.cumsum(-2) - reg_target.cumsum(-2)).abs() * reg_weight[..., None]).sum()
    losses = {"cls": cls / (num_pos + _EPS) * cls_weight, "reg": reg / (num_pos + _EPS) * reg_loss_weight}
    return losses, torch.where(w, mode, torch.full_like(mode, -1))


def motion_losses(motion_cls: Sequence[torch.Tensor], motion_reg: Sequence[torch.Tensor], indices: Sequence[Any],
                  batch: Mapping[str, Any]) -> Tuple[Dict[str, torch.Tensor], List[torch.Tensor]]:
    """`loss_motion_{cls,reg}_{i}` of every refine (targets through the det head's last-layer `indices`) and each
    refine's positive modes (B, A) (-1: no target). `batch`: agent_fut_offsets / agent_fut_masks (B lists)."""
    losses: Dict[str, torch.Tensor] = {}
    modes: List[torch.Tensor] = []
    for i, (mc, mr) in enumerate(zip(motion_cls, motion_reg)):
        target, weight, n = motion_targets(mr, indices, batch["agent_fut_offsets"], batch["agent_fut_masks"])
        parts, mode = motion_loss(mc, mr, target, weight, n)
        losses.update({f"loss_motion_{name}_{i}": v for name, v in parts.items()})
        modes.append(mode)
    return losses, modes


def select_command(plan: torch.Tensor, command: torch.Tensor, modes: int) -> torch.Tensor:
    """(B, 1, 3 K, ...) ordered by command -> (B, K, ...) of each sample's command (B,) long."""
    b = plan.shape[0]
    rows = plan.reshape(b, 3, modes, *plan.shape[3:])
    return rows[torch.arange(b, device=plan.device), command.to(plan.device).long()]


def mode_loss(cls_logits: torch.Tensor, reg_pred: torch.Tensor, mode: torch.Tensor, target: torch.Tensor,
              mask: torch.Tensor, cls_weight: float = PLAN_CLS_WEIGHT,
              reg_weight: float = PLAN_REG_WEIGHT) -> Dict[str, torch.Tensor]:
    """The planning core (SparseDrive's plan loss and DiffusionDrive's per cascade layer): focal one-hot at `mode`
    (weight any(mask)) mean over the B K elements, x cls_weight; L1 of that mode's per-step displacements (weight
    mask) mean over all B T 2 numbers (masked steps count in the denominator), x reg_weight.

    Args:
        cls_logits: (B, K). reg_pred: (B, K, T, 2). mode: (B,) long, the positive. target: (B, T, 2) per-step GT.
        mask: (B, T).
    """
    w = mask.any(-1).to(cls_logits)
    focal = sigmoid_focal_loss(cls_logits, mode, weight=w[:, None]) / cls_logits.numel()
    best = gather_mode(reg_pred, mode)
    l1 = ((best - target).abs() * mask[..., None]).sum() / best.numel()
    return {"cls": focal * cls_weight, "reg": l1 * reg_weight}


def status_loss(status: torch.Tensor, ego_status: torch.Tensor, weight: float = PLAN_STATUS_WEIGHT) -> torch.Tensor:
    """L1 of the predicted ego status (B, 1, 10) to the CAN-bus one (B, 10), mean over B 10, x weight."""
    return (status[:, 0] - ego_status.to(status)).abs().mean() * weight


def planning_loss(cls_logits: torch.Tensor, reg_pred: torch.Tensor, status: torch.Tensor, gt_traj: torch.Tensor,
                  gt_mask: torch.Tensor, command: torch.Tensor,
                  ego_status: torch.Tensor) -> Tuple[Dict[str, torch.Tensor], torch.Tensor]:
    """Planning losses on the GT command's K modes: `mode_loss` at the best *predicted* mode (`best_mode`), x0.5 /
    x1.0, and `status_loss`, x1.0.

    Args:
        cls_logits: (B, 1, 3 K). reg_pred: (B, 1, 3 K, T, 2). status: (B, 1, 10).
        gt_traj: (B, T, 2) absolute GT waypoints (lidar origin). gt_mask: (B, T). command: (B,) 0 right, 1 left,
            2 straight. ego_status: (B, 10).

    Returns:
        {"cls", "reg", "status"} and the positive mode (B,) long, an index into the command's K.
    """
    k = cls_logits.shape[-1] // 3
    cls, reg = select_command(cls_logits, command, k), select_command(reg_pred, command, k)
    target = absolute_to_steps(gt_traj.to(reg))
    mask = gt_mask.to(reg)
    mode = best_mode(reg, target, mask)
    return {**mode_loss(cls, reg, mode, target, mask), "status": status_loss(status, ego_status)}, mode


def head_losses(motion_cls: List[torch.Tensor], motion_reg: List[torch.Tensor], plan_cls: List[torch.Tensor],
                plan_reg: List[torch.Tensor], plan_status: List[torch.Tensor], indices: Sequence[Any],
                batch: Mapping[str, Any]) -> Tuple[Dict[str, torch.Tensor], Dict[str, List[torch.Tensor]]]:
    """Every refine's losses: `loss_motion_{cls,reg}_{i}` and `loss_plan_{cls,reg,status}_{i}`, and the positive
    modes they used, {"motion_mode": per refine (B, A) (-1: no target), "plan_mode": per refine (B,)}.

    `batch` fields read: agent_fut_offsets / agent_fut_masks (lists of B (G_b, 12, 2) / (G_b, 12)), ego_fut_trajs
    (B, 6, 2) absolute, ego_fut_masks (B, 6), command (B,), ego_status (B, 10).
    """
    out, motion_modes = motion_losses(motion_cls, motion_reg, indices, batch)
    plan_modes = []
    for i, (pc, pr, ps) in enumerate(zip(plan_cls, plan_reg, plan_status)):
        parts, mode = planning_loss(pc, pr, ps, batch["ego_fut_trajs"], batch["ego_fut_masks"], batch["command"],
                                    batch["ego_status"])
        out.update({f"loss_plan_{name}_{i}": v for name, v in parts.items()})
        plan_modes.append(mode)
    return out, {"motion_mode": motion_modes, "plan_mode": plan_modes}
