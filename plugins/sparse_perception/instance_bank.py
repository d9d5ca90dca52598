"""Instance bank: learnable anchors and features, plus the temporal cache propagated between frames.

Timestamps are float64 seconds; the frame change T_prev->cur = T_global_inv(cur) @ T_global(prev) is formed
in float64 and cast to the anchors' dtype only when applied.
"""
from __future__ import annotations

from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .box3d import COS_YAW, SIN_YAW, VX, W, X

Projector = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def project_box_anchors(anchor: torch.Tensor, T_prev2cur: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
    """Move box anchors of the previous frame into the current lidar frame.

        centre' = R (centre + v dt) + t,   (cos', sin') = R[:2, :2] (cos, sin),   v' = R v,   sizes unchanged.

    Args:
        anchor: (B, A, 11) previous-frame states. T_prev2cur: (B, 4, 4). dt: (B,) seconds, t_cur - t_prev.

    Returns:
        (B, A, 11) states in the current frame.
    """
    T = T_prev2cur.to(anchor.dtype)
    R, t = T[:, None, :3, :3], T[:, None, :3, 3]
    vel = anchor[..., VX:]
    nv = vel.shape[-1]
    centre = anchor[..., X:X + 3] + vel * dt.to(anchor.dtype)[:, None, None]
    centre = (R @ centre[..., None]).squeeze(-1) + t
    cos_sin = (R[..., :2, :2] @ anchor[..., [COS_YAW, SIN_YAW], None]).squeeze(-1)
    vel = (R[..., :nv, :nv] @ vel[..., None]).squeeze(-1)
    return torch.cat([centre, anchor[..., W:W + 3], cos_sin[..., [1, 0]], vel], dim=-1)


def project_point_anchors(anchor: torch.Tensor, T_prev2cur: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
    """Move flat (B, A, 2S) xy polylines into the current frame: p' = T[:2, :2] p + T[:2, 3]; dt is unused."""
    T = T_prev2cur.to(anchor.dtype)
    pts = anchor.unflatten(-1, (-1, 2))
    pts = torch.einsum("bij,basj->basi", T[:, :2, :2], pts) + T[:, None, None, :2, 3]
    return pts.flatten(-2)


def topk_gather(score: torch.Tensor, k: int, *tensors: torch.Tensor) -> Tuple[torch.Tensor, List[torch.Tensor]]:
    """Top-k of (B, N) scores; gathers each (B, N, ...) tensor at the same indices along dim 1."""
    score, idx = score.topk(k, dim=1)
    out = [x.gather(1, idx.reshape(idx.shape + (1,) * (x.dim() - 2)).expand(-1, -1, *x.shape[2:])) for x in tensors]
    return score, out





class InstanceBank(nn.Module):
    """Anchors, instance features and the temporal cache of one head (detection or map).

    Args:
        anchor: (A, S) initial anchors (k-means), or (A, S_pts, 2) polylines, flattened to (A, 2 S_pts).
        embed_dims: D.
        num_temp_instances: cached instances carried to the next frame (600 det, 0 map in stage 1).
        projector: moves cached anchors between frames (`project_box_anchors` / `project_point_anchors`);
            None leaves them unchanged.
        confidence_decay: factor on the carried confidences (0.6).
        max_time_interval: seconds; a larger |dt| counts as a sequence break (2 s).
        default_time_interval: dt used without history or on a break (0.5 s).
        anchor_grad, feat_grad: learn the anchors / the instance feature (det: True / False, map: True / True).
            A learned feature is Xavier-uniform initialised, a fixed one is zero.
    """

    def __init__(self, anchor: "np.ndarray | torch.Tensor", embed_dims: int = 256, num_temp_instances: int = 0,
                 projector: Optional[Projector] = None, confidence_decay: float = 0.6,
                 max_time_interval: float = 2.0, default_time_interval: float = 0.5, anchor_grad: bool = True,
                 feat_grad: bool = True):
        super().__init__()
        anchor = torch.as_tensor(np.asarray(anchor), dtype=torch.float32)
        anchor = anchor.flatten(1) if anchor.dim() == 3 else anchor
        self.num_anchor, self.embed_dims = anchor.shape[0], embed_dims
        if not 0 <= num_temp_instances < self.num_anchor:
            raise ValueError(f"num_temp_instances must be in [0, {self.num_anchor}), got {num_temp_instances}")
        self.num_temp_instances, self.projector = num_temp_instances, projector
        self.confidence_decay, self.max_time_interval = confidence_decay, max_time_interval
        self.default_time_interval = default_time_interval
        self.anchor = nn.Parameter(anchor.clone(), requires_grad=anchor_grad)
        feature = torch.zeros(self.num_anchor, embed_dims)
        if feat_grad:
            nn.init.xavier_uniform_(feature)
        self.instance_feature = nn.Parameter(feature, requires_grad=feat_grad)
        self.reset()

    def reset(self) -> None:
        """Forget the temporal state (start of a new stream)."""
        self.cached_feature: Optional[torch.Tensor] = None  # (B, T, D)
        self.cached_anchor: Optional[torch.Tensor] = None  # (B, T, S)
        self.cached_timestamp: Optional[torch.Tensor] = None  # (B,) float64 seconds
        self.cached_T_global: Optional[torch.Tensor] = None  # (B, 4, 4) float64, lidar -> global
        self.mask: Optional[torch.Tensor] = None  # (B,) bool, history usable
        self.confidence: Optional[torch.Tensor] = None  # (B, T) cached sigmoid scores
        self.temp_confidence: Optional[torch.Tensor] = None  # (B, A) scores of the last cached frame
        self.instance_id: Optional[torch.Tensor] = None  # (B, A) long, -1 = none
        self.prev_id = 0

    _STATE = ("cached_feature", "cached_anchor", "cached_timestamp", "cached_T_global", "mask", "confidence",
              "temp_confidence", "instance_id")

    def get_extra_state(self) -> Dict[str, Any]:
        """The temporal cache (tensors or None) and the id counter, so that checkpoints taken between frames of a
        training stream resume exactly (`state_dict` key `<prefix>instance_bank._extra_state`)."""
        state: Dict[str, Any] = {k: getattr(self, k) for k in self._STATE}
        state["prev_id"] = int(self.prev_id)
        return state

    def set_extra_state(self, state: Dict[str, Any]) -> None:
        """Restore what `get_extra_state` returned (tensors are moved to the anchors' device)."""
        self.reset()
        device = self.anchor.device
        for k in self._STATE:
            value = state.get(k)
            setattr(self, k, value.to(device) if isinstance(value, torch.Tensor) else None)
        self.prev_id = int(state.get("prev_id", 0))

    def get(self, batch_size: int, timestamp: torch.Tensor, T_global: torch.Tensor, T_global_inv: torch.Tensor):
        """Start a frame.

        Args:
            batch_size: B. timestamp: (B,) float64 seconds. T_global, T_global_inv: (B, 4, 4) lidar <-> global.

        Returns:
            instance_feature (B, A, D), anchor (B, A, S), cached_feature (B, T, D) or None,
            cached_anchor (B, T, S) projected into the current frame, or None, time_interval (B,) seconds.
        """
        feature = self.instance_feature[None].expand(batch_size, -1, -1)
        anchor = self.anchor[None].expand(batch_size, -1, -1)
        if self.cached_anchor is None or self.cached_anchor.shape[0] != batch_size:
            self.reset()
            return feature, anchor, None, None, feature.new_full((batch_size,), self.default_time_interval)
        dt = timestamp.double() - self.cached_timestamp.double()
        self.mask = dt.abs() <= self.max_time_interval
        if self.projector is not None:
            T_prev2cur = T_global_inv.double() @ self.cached_T_global.double()
            self.cached_anchor = self.projector(self.cached_anchor, T_prev2cur, dt)
        dt = dt.to(feature.dtype)
        interval = torch.where((dt != 0) & self.mask, dt, dt.new_tensor(self.default_time_interval))
        return feature, anchor, self.cached_feature, self.cached_anchor, interval

    def update(self, instance_feature: torch.Tensor, anchor: torch.Tensor,
               cls_logits: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """Merge the cache into the current instances (after the single-frame decoder layers).

        Keeps the top A - T current instances by max class logit, prepends the T cached ones; batch elements
        whose history is unusable keep their current A instances and lose their cached confidences and ids.

        Args:
            instance_feature: (B, A, D). anchor: (B, A, S). cls_logits: (B, A, C).
        """
        if self.cached_feature is None:
            return instance_feature, anchor
        n_cur = self.num_anchor - self.num_temp_instances
        _, (sel_feat, sel_anchor) = topk_gather(cls_logits.max(dim=-1).values, n_cur, instance_feature, anchor)
        m = self.mask[:, None, None]
        instance_feature = torch.where(m, torch.cat([self.cached_feature, sel_feat], dim=1), instance_feature)
        anchor = torch.where(m, torch.cat([self.cached_anchor, sel_anchor], dim=1), anchor)
        self.confidence = torch.where(self.mask[:, None], self.confidence, self.confidence.new_tensor(0.0))
        if self.instance_id is not None:
            self.instance_id = torch.where(self.mask[:, None], self.instance_id, self.instance_id.new_tensor(-1))
        return instance_feature, anchor

    def cache(self, instance_feature: torch.Tensor, anchor: torch.Tensor, cls_logits: torch.Tensor,
              timestamp: torch.Tensor, T_global: torch.Tensor) -> None:
        """End a frame: keep the top-T instances (detached) by max sigmoid score, with decayed carried scores.

        Args:
            instance_feature: (B, A, D). anchor: (B, A, S). cls_logits: (B, A, C).
            timestamp: (B,) float64 seconds. T_global: (B, 4, 4) lidar -> global of this frame.
        """
        if self.num_temp_instances <= 0:
            return
        conf = cls_logits.detach().max(dim=-1).values.sigmoid()
        if self.confidence is not None:
            t = self.num_temp_instances
            conf = torch.cat([torch.maximum(self.confidence * self.confidence_decay, conf[:, :t]), conf[:, t:]], 1)
        self.temp_confidence = conf
        self.confidence, (self.cached_feature, self.cached_anchor) = topk_gather(
            conf, self.num_temp_instances, instance_feature.detach(), anchor.detach())
        self.cached_timestamp, self.cached_T_global = timestamp.double(), T_global.double()

    def get_instance_id(self, cls_logits: torch.Tensor, threshold: Optional[float] = None) -> torch.Tensor:
        """Ids of the current A instances: carried ids for the first T, new ids for the rest (score >= threshold).

        Call after `cache`. Returns (B, A) long, -1 where no id was given. The top-T ids are kept for the next frame.
        """
        conf = cls_logits.max(dim=-1).values.sigmoid()
        ids = torch.full(conf.shape, -1, dtype=torch.long, device=conf.device)
        if self.instance_id is not None and self.instance_id.shape[0] == ids.shape[0]:
            ids[:, :self.instance_id.shape[1]] = self.instance_id
        new = ids < 0
        if threshold is not None:
            new &= conf >= threshold
        n_new = int(new.sum())
        ids[new] = torch.arange(n_new, device=ids.device) + self.prev_id
        self.prev_id += n_new
        temp = self.temp_confidence if self.temp_confidence is not None else conf
        _, (kept,) = topk_gather(temp, self.num_temp_instances, ids[..., None])
        self.instance_id = F.pad(kept[..., 0], (0, self.num_anchor - self.num_temp_instances), value=-1)
        return ids
