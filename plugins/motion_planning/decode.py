"""Decoding of the motion planner: agent trajectories for the decoded boxes, and the hierarchical planning decoder
(GT-command row, collision-aware rescoring, argmax).

Frames: current LIDAR_TOP frame (x right, y forward), metres; boxes here are 7-d BEV-checked states
[x, y, z, w (along the heading), l, h, yaw (from +x)], as the reference's rescoring uses them.
"""
from __future__ import annotations

import math
from typing import Dict, List, Mapping, Sequence, Union

import torch

from ddeval_plugins.sparse_perception.box3d import COS_YAW, SIN_YAW, W, X, decode_box

from .instance_queue import EGO_SIZE

#: Reference rescoring settings (HierarchicalPlanningDecoder.rescore).
SCORE_THRESH, STATIC_DIST, DIM_SCALE, EGO_OFFSET, COLLISION_PENALTY = 0.5, 0.5, 1.1, 0.5, -999.0
_FILTERED = 1e6


def trajectory_yaw(traj: torch.Tensor, start_yaw: Union[torch.Tensor, float],
                   static_dist: float = STATIC_DIST) -> torch.Tensor:
    """Headings (..., P) along points (..., P, 2): central differences inside, one-sided at the end, `start_yaw`
    (scalar or (...,)) at point 0, and `start_yaw` everywhere when the path moves less than `static_dist` m."""
    yaw = traj.new_zeros(traj.shape[:-1])
    yaw[..., 1:-1] = torch.atan2(traj[..., 2:, 1] - traj[..., :-2, 1], traj[..., 2:, 0] - traj[..., :-2, 0])
    yaw[..., -1] = torch.atan2(traj[..., -1, 1] - traj[..., -2, 1], traj[..., -1, 0] - traj[..., -2, 0])
    yaw[..., 0] = start_yaw
    static = torch.linalg.norm(traj[..., -1, :] - traj[..., 0, :], dim=-1) < static_dist
    return torch.where(static[..., None], yaw[..., :1], yaw)


def bev_corners(boxes: torch.Tensor) -> torch.Tensor:
    """(N, 7) boxes -> (N, 4, 2) BEV corners, (+-w/2, +-l/2) rotated by yaw about the centre."""
    sx = torch.tensor([-0.5, -0.5, 0.5, 0.5], dtype=boxes.dtype, device=boxes.device)
    sy = torch.tensor([-0.5, 0.5, 0.5, -0.5], dtype=boxes.dtype, device=boxes.device)
    lx, ly = boxes[:, 3:4] * sx, boxes[:, 4:5] * sy
    c, s = boxes[:, 6:7].cos(), boxes[:, 6:7].sin()
    return torch.stack([c * lx - s * ly + boxes[:, 0:1], s * lx + c * ly + boxes[:, 1:2]], dim=-1)


def corners_in_box(boxes1: torch.Tensor, boxes2: torch.Tensor) -> torch.Tensor:
    """(N,) bool: any BEV corner of boxes2[n] lies inside (or on) boxes1[n]."""
    corners = bev_corners(boxes2) - boxes1[:, None, :2]
    c, s = boxes1[:, 6:7].cos(), boxes1[:, 6:7].sin()
    u = c * corners[..., 0] + s * corners[..., 1]  # rotate by -yaw1
    v = -s * corners[..., 0] + c * corners[..., 1]
    inside = (u.abs() <= boxes1[:, 3:4] / 2) & (v.abs() <= boxes1[:, 4:5] / 2)
    return inside.any(dim=-1)


def check_collision(boxes1: torch.Tensor, boxes2: torch.Tensor) -> torch.Tensor:
    """(N,) bool: a corner of either box of each pair lies inside the other (the reference's rough test)."""
    if boxes1.shape[0] == 0:
        return torch.zeros(0, dtype=torch.bool, device=boxes1.device)
    return corners_in_box(boxes1, boxes2) | corners_in_box(boxes2, boxes1)


def _with_origin(traj: torch.Tensor) -> torch.Tensor:
    return torch.cat([traj.new_zeros(*traj.shape[:-2], 1, 2), traj], dim=-2)


def ego_boxes(plan: torch.Tensor, dim_scale: float = DIM_SCALE) -> torch.Tensor:
    """(B, K, T, 2) cumulative ego plans -> (B, K, T, 7) boxes of size EGO_SIZE x dim_scale, heading from the path
    (pi / 2 at the origin)."""
    path = _with_origin(plan)
    box = plan.new_zeros(*path.shape[:-1], 7)
    box[..., :2] = path
    box[..., 3:6] = plan.new_tensor(EGO_SIZE) * dim_scale
    box[..., 6] = trajectory_yaw(path, math.pi / 2)
    return box[..., 1:, :]


def agent_boxes(motion_cls: torch.Tensor, motion_reg: torch.Tensor, det_boxes: torch.Tensor,
                det_conf: torch.Tensor, steps: int, score_thresh: float = SCORE_THRESH) -> torch.Tensor:
    """(B, A, 1, T, 7) boxes along each agent's top motion mode (first `steps` steps, cumsum + centre), det sizes,
    heading from the path starting at the box yaw; agents below `score_thresh` are moved to 1e6.

    Args:
        motion_cls: (B, A, M) logits. motion_reg: (B, A, M, T_m, 2) steps. det_boxes: (B, A, 11) states.
        det_conf: (B, A) max class sigmoid.
    """
    top = motion_cls.argmax(dim=-1)
    reg = motion_reg[..., :steps, :].cumsum(-2)
    idx = top[..., None, None, None].expand(-1, -1, 1, steps, 2)
    path = _with_origin(reg.gather(2, idx)) + det_boxes[:, :, None, None, X:X + 2]
    box = path.new_zeros(*path.shape[:-1], 7)
    box[..., :2] = path
    box[..., 3:6] = det_boxes[:, :, None, None, W:W + 3].exp()
    yaw0 = torch.atan2(det_boxes[..., SIN_YAW], det_boxes[..., COS_YAW])
    box[..., 6] = trajectory_yaw(path, yaw0[..., None].expand(-1, -1, 1))
    box[det_conf < score_thresh] = _FILTERED
    return box[..., 1:, :]


def shift_ego_boxes(flat: torch.Tensor, reference_bug: bool, offset: float = EGO_OFFSET) -> torch.Tensor:
    """Move the flat (N, 7) ego boxes `offset` m forward along their heading, or (`reference_bug`) reproduce the
    reference, which indexes rows instead of columns: row 0 += offset cos(row 6), row 1 += offset sin(row 6), so
    no box is shifted and the first two flattened boxes are corrupted. With 6 boxes or fewer there is no row 6,
    so nothing changes; every real call has A x M x K x T > 6 rows."""
    flat = flat.clone()
    if not reference_bug:
        flat[:, 0] += offset * flat[:, 6].cos()
        flat[:, 1] += offset * flat[:, 6].sin()
    elif flat.shape[0] > 6:
        flat[0] += offset * flat[6].cos()
        flat[1] += offset * flat[6].sin()
    return flat


def collision_modes(ego: torch.Tensor, agents: torch.Tensor, reference_bug: bool = True) -> torch.Tensor:
    """(B, K) bool: ego mode k collides with some agent at some step. ego (B, K, T, 7), agents (B, A, M, T, 7)."""
    b, k, t, _ = ego.shape
    a, m = agents.shape[1:3]
    ego_flat = ego[:, None, None].expand(b, a, m, k, t, 7).reshape(-1, 7)
    agent_flat = agents[:, :, :, None].expand(b, a, m, k, t, 7).reshape(-1, 7)
    col = check_collision(shift_ego_boxes(ego_flat, reference_bug), agent_flat)
    return col.reshape(b, a, m, k, t).permute(0, 3, 1, 2, 4).flatten(2).any(dim=-1)


def rescore(plan_cls: torch.Tensor, plan: torch.Tensor, motion_cls: torch.Tensor, motion_reg: torch.Tensor,
            det_boxes: torch.Tensor, det_conf: torch.Tensor, reference_bug: bool = True) -> torch.Tensor:
    """plan_cls (B, K) + COLLISION_PENALTY on every colliding mode, unless all K collide. plan (B, K, T, 2)
    cumulative; motion and det as `agent_boxes`."""
    col = collision_modes(ego_boxes(plan), agent_boxes(motion_cls, motion_reg, det_boxes, det_conf,
                                                       plan.shape[-2]), reference_bug)
    col = col & ~col.all(dim=-1, keepdim=True)
    return plan_cls + col.to(plan_cls) * COLLISION_PENALTY


def decode_planning(plan_cls: torch.Tensor, plan_reg: torch.Tensor, command: torch.Tensor,
                    motion_cls: torch.Tensor, motion_reg: torch.Tensor, det_boxes: torch.Tensor,
                    det_cls: torch.Tensor, use_rescore: bool = True,
                    reference_bug: bool = True) -> Dict[str, torch.Tensor]:
    """The hierarchical planning decoder.

    Args:
        plan_cls: (B, 1, 3 K) logits. plan_reg: (B, 1, 3 K, T, 2) steps. command: (B,) 0 right, 1 left, 2 straight.
        motion_cls, motion_reg: the last refine's (B, A, M), (B, A, M, T_m, 2). det_boxes: (B, A, 11) the det
        head's last states. det_cls: (B, A, C) its logits.

    Returns:
        plan (B, T, 2) the chosen mode of the command row; candidates (B, K, T, 2) and scores (B, K) (sigmoid of the
        rescored logits) of that row; all_candidates (B, 3, K, T, 2), all_scores (B, 3, K); mode (B,).
    """
    b, k = plan_cls.shape[0], plan_cls.shape[-1] // 3
    cls_all = plan_cls.reshape(b, 3, k).clone()
    traj_all = plan_reg.reshape(b, 3, k, *plan_reg.shape[-2:]).cumsum(-2)
    rows, cmd = torch.arange(b, device=plan_cls.device), command.to(plan_cls.device).long()
    cls, traj = cls_all[rows, cmd], traj_all[rows, cmd]  # the command row (advanced indexing: copies)
    if use_rescore:
        conf = det_cls.sigmoid().max(dim=-1).values
        cls = rescore(cls, traj, motion_cls, motion_reg, det_boxes, conf, reference_bug)
    cls_all[rows, cmd] = cls
    mode = cls.argmax(dim=-1)
    # one sigmoid over every row: the command row's scores are then those of all_scores bit for bit (torch's CPU
    # sigmoid of a value can differ in the last bit with the length of the tensor it is in: seen, a 5- to 9-long
    # tensor gives the one-element result, a 24-long one a value one ulp away)
    scores_all = cls_all.sigmoid()
    return {"plan": traj[rows, mode], "candidates": traj, "scores": scores_all[rows, cmd], "all_candidates": traj_all,
            "all_scores": scores_all, "mode": mode}


def raw_motion_outputs(motion_cls: torch.Tensor, motion_reg: torch.Tensor, period: torch.Tensor,
                       ego_period: torch.Tensor, queue_anchor: torch.Tensor,
                       queue_mask: torch.Tensor) -> Dict[str, torch.Tensor]:
    """The motion head's raw per-slot outputs of a frame (every one of the A detection slots, not only the decoded
    boxes; on the CPU), to compare with another implementation.

    Args:
        motion_cls: (B, A, M) the last refine's logits. motion_reg: (B, A, M, T_m, 2) its per-step displacements.
        period: (B, A) tracked frames per slot. ego_period: (B, 1). queue_anchor: (B, A + 1, L, 11) the queued
        box states, projected into this frame (agents, then the ego; oldest first). queue_mask: (B, A + 1, L) bool
        key padding mask (True = ignored).

    Returns:
        {"motion_classification", "motion_prediction", "period", "ego_period", "queue_boxes" (B, A + 1, L, 10)
        decoded [x, y, z, w, l, h, yaw, vx, vy, vz] (lidar frame, m, rad, m/s), "queue_mask"}.
    """
    values = {"motion_classification": motion_cls, "motion_prediction": motion_reg, "period": period,
              "ego_period": ego_period, "queue_boxes": decode_box(queue_anchor), "queue_mask": queue_mask}
    return {k: v.detach().cpu() for k, v in values.items()}


def decode_motion(motion_cls: torch.Tensor, motion_reg: torch.Tensor,
                  detections: Sequence[Mapping[str, torch.Tensor]]) -> List[Dict[str, torch.Tensor]]:
    """Per sample, the trajectories of the decoded boxes: (n, M, T, 2) absolute = cumsum(steps) + box centre, and
    (n, M) sigmoid mode probabilities; `detections` are `decode_detections` results with `indices` (n,)."""
    out = []
    for i, det in enumerate(detections):
        idx = det["indices"].to(motion_reg.device)
        centre = det["boxes_3d"][:, None, None, :2].to(motion_reg)
        out.append({"trajectories": (motion_reg[i, idx].cumsum(-2) + centre).cpu(),
                    "probabilities": motion_cls[i, idx].sigmoid().cpu()})
    return out
