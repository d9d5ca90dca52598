"""Instance queue of SparseDrive's motion planner: the last few frames of agent and ego features, by instance id.

Frames: every queued anchor is in the *current* keyframe's LIDAR_TOP frame (it is moved by the ego motion at the
start of each frame, without velocity compensation); features are D-dimensional; timestamps are not needed (the
sequence-break mask comes from the detection instance bank).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from ddeval.errors import InputError
from ddeval_plugins.sparse_perception.box3d import VY
from ddeval_plugins.sparse_perception.instance_bank import project_box_anchors

from .layers import STATUS_DIMS

#: The ego box of the reference, box-state layout (spec §0.1): centre 0.5 m ahead of the lidar, z = -1.84 + 1.56 / 2,
#: log sizes of (4.08 long, 1.73 wide, 1.56 high), heading +y (sin 1, cos 0), zero velocity.
EGO_SIZE = (4.08, 1.73, 1.56)
EGO_ANCHOR = (0.0, 0.5, -1.84 + EGO_SIZE[2] / 2, float(np.log(EGO_SIZE[0])), float(np.log(EGO_SIZE[1])),
              float(np.log(EGO_SIZE[2])), 1.0, 0.0, 0.0, 0.0, 0.0)
#: Index of the longitudinal velocity in the 10-d ego status (spec §0.5).
STATUS_VELOCITY = 6
#: Where the ego anchor's VY comes from: "predicted" = the previous frame's predicted ego status (the reference),
#: "can_bus" = this frame's CAN-bus speed (an ego-status input, as the "w/ ego status" planners of the field).
EGO_ANCHOR_SPEEDS = ("predicted", "can_bus")


@dataclass
class QueueOutput:
    """What `InstanceQueue.get` returns for one frame of B samples with A agents (N = A + 1, the ego last), L queued
    frames (oldest first, the current frame last), lidar frame of the current keyframe.

    Attributes:
        ego_feature: (B, 1, D) the ego query of this frame (from CAM_FRONT's stride-32 map; plus the embedded
            CAN-bus ego status with `ego_status_embed`).
        ego_anchor: (B, 1, 11) the ego box state; VY = the previous frame's predicted speed (0 after a break), or
            this frame's CAN-bus speed with `ego_anchor_speed="can_bus"`.
        temp_feature: (B, N, L, D) queued features (re-indexed to the current agents; zeros where untracked).
        temp_anchor: (B, N, L, 11) queued box states, ego-motion projected into the current frame.
        temp_mask: (B, N, L) bool key padding mask, True = ignore (older than the tracked period).
    """

    ego_feature: torch.Tensor
    ego_anchor: torch.Tensor
    temp_feature: torch.Tensor
    temp_anchor: torch.Tensor
    temp_mask: torch.Tensor


def period_mask(period: torch.Tensor, length: int) -> torch.Tensor:
    """Key padding mask (B, N, L) of a queue of `length` frames (oldest first) from `period` (B, N) tracked frames:
    position j holds the value L - j and is masked (True) where that value exceeds the period."""
    age = torch.arange(length, 0, -1, device=period.device)
    return age[None, None] > period[..., None]


def match_by_id(instance_id: torch.Tensor, prev_id: torch.Tensor, prev_confidence: Optional[torch.Tensor],
                threshold: float) -> torch.Tensor:
    """(B, A) current ids x (B, A') previous ids -> (B, A, A') float 0/1 match matrix.

    A previous instance counts only with confidence > `threshold` (when threshold > 0) and a valid id (>= 0; the
    reference gives every instance an id, so this only matters with an id score threshold).
    """
    match = (instance_id[..., None] == prev_id[:, None]) & (prev_id >= 0)[:, None]
    if threshold > 0 and prev_confidence is not None:
        match = match & (prev_confidence > threshold)[:, None]
    return match.to(torch.float32)


def ego_status_encoder(embed_dims: int) -> nn.Sequential:
    """10-d CAN-bus ego status (acceleration m/s^2, rotation rate rad/s, velocity m/s, steering angle; spec §0.5)
    -> (.., D): Linear-ReLU-Linear-LayerNorm."""
    return nn.Sequential(nn.Linear(STATUS_DIMS, embed_dims), nn.ReLU(inplace=True),
                         nn.Linear(embed_dims, embed_dims), nn.LayerNorm(embed_dims))


def checked_ego_status(ego_status: Optional[torch.Tensor], batch_size: int) -> torch.Tensor:
    """The batch's (B, 10) ego status, or one InputError naming what the planner needs and what it got."""
    expected = f"field 'ego_status' ({batch_size}, {STATUS_DIMS}) CAN bus (ego_anchor_speed='can_bus' or " \
               "ego_status_embed=True)"
    if ego_status is None:
        raise InputError("motion planner batch", expected, "none",
                         "use a loader that gives the ego status (images or features), or the reference settings "
                         "(ego_anchor_speed='predicted', ego_status_embed=False)")
    if tuple(ego_status.shape) != (batch_size, STATUS_DIMS):
        raise InputError("motion planner batch", expected, f"shape {tuple(ego_status.shape)}")
    if not torch.isfinite(ego_status).all():
        raise InputError("motion planner batch", expected + " with finite values", "NaN or inf",
                         "check the CAN-bus data of these samples (ddeval create-data)")
    return ego_status


class InstanceQueue(nn.Module):
    """Agent and ego queues (`queue_length` frames), the ego feature encoder and the fixed ego anchor.

    Per frame: `get` (project the queued anchors by the ego motion, re-index the agent queue by instance id, append
    the current detections and ego, return the queues with their masks), then `cache` (confidences, ids and pose
    of this frame; the ego status for the next ego anchor; the refined ego feature replaces the queued one).

    The queue is part of the state dict (`get_extra_state`), so checkpoints taken mid-stream resume exactly.

    Args:
        embed_dims: D. queue_length: L (4). tracking_threshold: previous confidence needed to keep a track (0.2).
        feature_map_scale: (h, w) of the stride-32 map (8, 22 for 256 x 704 input); the average pool is
            (h // 2, w // 2), i.e. the whole map after the stride-2 conv.
        ego_anchor: the 11-d ego box state.
        ego_anchor_speed: "predicted" (the reference) or "can_bus" (see `EGO_ANCHOR_SPEEDS`).
        ego_status_embed: add an embedding of this frame's 10-d CAN-bus ego status to the ego query
            (`ego_status_encoder`: Linear-ReLU-Linear-LayerNorm), as the field's "w/ ego status" planners (VAD,
            BEV-Planner) feed it; not the reference, which never reads the ego status (spec §0.5).
    """

    def __init__(self, embed_dims: int = 256, queue_length: int = 4, tracking_threshold: float = 0.2,
                 feature_map_scale: Tuple[int, int] = (8, 22), ego_anchor: Sequence[float] = EGO_ANCHOR,
                 ego_anchor_speed: str = "predicted", ego_status_embed: bool = False):
        super().__init__()
        if queue_length < 1:
            raise InputError("instance_queue.queue_length", "at least 1", str(queue_length))
        if ego_anchor_speed not in EGO_ANCHOR_SPEEDS:
            raise InputError("instance_queue.ego_anchor_speed", f"one of {list(EGO_ANCHOR_SPEEDS)}",
                             repr(ego_anchor_speed))
        self.ego_anchor_speed = ego_anchor_speed
        self.embed_dims, self.queue_length, self.tracking_threshold = embed_dims, queue_length, tracking_threshold
        self.feature_map_scale = (int(feature_map_scale[0]), int(feature_map_scale[1]))
        kernel = tuple(max(int(s) // 2, 1) for s in feature_map_scale)
        self.ego_feature_encoder = nn.Sequential(
            nn.Conv2d(embed_dims, embed_dims, 3, stride=1, padding=1, bias=False),
            nn.BatchNorm2d(embed_dims),
            nn.Conv2d(embed_dims, embed_dims, 3, stride=2, padding=1, bias=False),
            nn.BatchNorm2d(embed_dims),
            nn.ReLU(),
            nn.AvgPool2d(kernel),
        )
        self.ego_anchor = nn.Parameter(torch.tensor([list(ego_anchor)], dtype=torch.float32), requires_grad=False)
        self.ego_status_encoder = ego_status_encoder(embed_dims) if ego_status_embed else None
        self.reset()

    @property
    def reads_ego_status(self) -> bool:
        """Whether `get` needs this frame's CAN-bus ego status (the planner then declares `inputs.ego_status`)."""
        return self.ego_anchor_speed == "can_bus" or self.ego_status_encoder is not None

    def reset(self) -> None:
        """Forget every queued frame (start of a stream)."""
        self.feature_queue: List[torch.Tensor] = []  # L x (B, A, D)
        self.anchor_queue: List[torch.Tensor] = []  # L x (B, A, 11)
        self.period: Optional[torch.Tensor] = None  # (B, A) long
        self.prev_instance_id: Optional[torch.Tensor] = None  # (B, A) long
        self.prev_confidence: Optional[torch.Tensor] = None  # (B, A)
        self.prev_T_global: Optional[torch.Tensor] = None  # (B, 4, 4) float64 lidar -> global
        self.ego_feature_queue: List[torch.Tensor] = []  # L x (B, 1, D)
        self.ego_anchor_queue: List[torch.Tensor] = []  # L x (B, 1, 11)
        self.ego_period: Optional[torch.Tensor] = None  # (B, 1) long
        self.prev_ego_status: Optional[torch.Tensor] = None  # (B, 1, 10)

    _TENSORS = ("period", "prev_instance_id", "prev_confidence", "prev_T_global", "ego_period", "prev_ego_status")
    _LISTS = ("feature_queue", "anchor_queue", "ego_feature_queue", "ego_anchor_queue")

    def get_extra_state(self) -> Dict[str, Any]:
        """The queues and counters (`state_dict` key `<prefix>instance_queue._extra_state`)."""
        state: Dict[str, Any] = {k: getattr(self, k) for k in self._TENSORS}
        state.update({k: list(getattr(self, k)) for k in self._LISTS})
        return state

    def set_extra_state(self, state: Dict[str, Any]) -> None:
        """Restore what `get_extra_state` returned (moved to the parameters' device)."""
        self.reset()
        device = self.ego_anchor.device
        for k in self._TENSORS:
            v = state.get(k)
            setattr(self, k, v.to(device) if isinstance(v, torch.Tensor) else None)
        for k in self._LISTS:
            setattr(self, k, [v.to(device) for v in state.get(k, [])])

    def ego_feature(self, feature_map: torch.Tensor) -> torch.Tensor:
        """CAM_FRONT's stride-32 FPN map (B, D, h, w) -> the ego query (B, 1, D)."""
        out = self.ego_feature_encoder(feature_map)
        if out.shape[-2:] != (1, 1):
            raise InputError("ego feature map", "a stride-32 map pooling to 1 x 1 (feature_map_scale of the "
                             "config = its (h, w))", f"{tuple(feature_map.shape[-2:])} pooled to "
                             f"{tuple(out.shape[-2:])}", "set feature_map_scale to (H / 32, W / 32) of the input")
        return out.flatten(1)[:, None]

    def get(self, instance_feature: torch.Tensor, det_anchor: torch.Tensor, instance_id: torch.Tensor,
            feature_map: torch.Tensor, T_global_inv: torch.Tensor, mask: Optional[torch.Tensor],
            ego_status: Optional[torch.Tensor] = None) -> QueueOutput:
        """Start a frame.

        Args:
            instance_feature: (B, A, D) the detection head's last-layer features. det_anchor: (B, A, 11) its last
                predicted box states. instance_id: (B, A) long ids. feature_map: (B, D, h, w) CAM_FRONT stride 32.
            T_global_inv: (B, 4, 4) global -> current lidar. mask: (B,) bool, the detection bank's "history usable"
                (None = no history: a sequence break for every sample).
            ego_status: (B, 10) this frame's CAN-bus ego status (needed with `ego_anchor_speed="can_bus"` or
                `ego_status_embed`).
        """
        b = instance_feature.shape[0]
        if self.reads_ego_status:
            ego_status = checked_ego_status(ego_status, b)
        if self.period is not None and self.period.shape[0] == b:
            self._project(T_global_inv)
        else:
            self.reset()
        keep = torch.zeros(b, dtype=torch.bool, device=instance_feature.device) if mask is None else mask.bool()
        self._push_agents(instance_feature, det_anchor, instance_id)
        ego_feature = self.ego_feature(feature_map)
        if self.ego_status_encoder is not None:
            ego_feature = ego_feature + self.ego_status_encoder(ego_status.to(ego_feature))[:, None]
        ego_anchor = self._ego_anchor(b, keep, ego_status)
        self._push_ego(ego_feature, ego_anchor, keep)
        period = torch.cat([self.period, self.ego_period], dim=1)
        temp_feature = torch.cat([torch.stack(self.feature_queue, 2), torch.stack(self.ego_feature_queue, 2)], 1)
        temp_anchor = torch.cat([torch.stack(self.anchor_queue, 2), torch.stack(self.ego_anchor_queue, 2)], 1)
        return QueueOutput(ego_feature, ego_anchor, temp_feature, temp_anchor,
                           period_mask(period, len(self.anchor_queue)))

    def _project(self, T_global_inv: torch.Tensor) -> None:
        """Move every queued anchor from the previous frame into the current one (no velocity term)."""
        T = T_global_inv.double() @ self.prev_T_global.double()
        dt = T.new_zeros(T.shape[0])
        self.anchor_queue = [project_box_anchors(a, T, dt) for a in self.anchor_queue]
        self.ego_anchor_queue = [project_box_anchors(a, T, dt) for a in self.ego_anchor_queue]

    def _push_agents(self, feature: torch.Tensor, anchor: torch.Tensor, instance_id: torch.Tensor) -> None:
        if self.period is None:
            self.period = torch.zeros(feature.shape[:2], dtype=torch.long, device=feature.device)
        else:
            m = match_by_id(instance_id, self.prev_instance_id, self.prev_confidence, self.tracking_threshold)
            self.feature_queue = [torch.einsum("bij,bjd->bid", m.to(f), f) for f in self.feature_queue]
            self.anchor_queue = [torch.einsum("bij,bjd->bid", m.to(a), a) for a in self.anchor_queue]
            self.period = torch.einsum("bij,bj->bi", m, self.period.float()).round().long()
        self.period = self._enqueue(self.feature_queue, self.anchor_queue, self.period, feature, anchor)

    def _ego_anchor(self, b: int, keep: torch.Tensor, ego_status: Optional[torch.Tensor]) -> torch.Tensor:
        anchor = self.ego_anchor[None].repeat(b, 1, 1)
        if self.ego_anchor_speed == "can_bus":
            anchor[..., VY] = ego_status[:, None, STATUS_VELOCITY].to(anchor)
        elif self.prev_ego_status is not None:
            speed = torch.where(keep[:, None], self.prev_ego_status[..., STATUS_VELOCITY], 0.0)
            anchor[..., VY] = speed.to(anchor)
        return anchor

    def _push_ego(self, ego_feature: torch.Tensor, ego_anchor: torch.Tensor, keep: torch.Tensor) -> None:
        if self.ego_period is None:
            self.ego_period = torch.zeros((ego_feature.shape[0], 1), dtype=torch.long, device=ego_feature.device)
        else:
            self.ego_period = torch.where(keep[:, None], self.ego_period, 0)
        self.ego_period = self._enqueue(self.ego_feature_queue, self.ego_anchor_queue, self.ego_period, ego_feature,
                                        ego_anchor)

    def _enqueue(self, features: List[torch.Tensor], anchors: List[torch.Tensor], period: torch.Tensor,
                 feature: torch.Tensor, anchor: torch.Tensor) -> torch.Tensor:
        """Append one frame to a (feature, anchor) queue pair in place, dropping the oldest beyond queue_length;
        returns the period advanced by one frame."""
        features.append(feature.detach())
        anchors.append(anchor.detach())
        if len(features) > self.queue_length:
            features.pop(0)
            anchors.pop(0)
        return (period + 1).clamp(0, self.queue_length)

    def cache(self, det_confidence: torch.Tensor, instance_id: torch.Tensor, T_global: torch.Tensor,
              ego_feature: torch.Tensor, ego_status: torch.Tensor) -> None:
        """End a frame: (B, A) max class sigmoid and (B, A) ids of the detections, (B, 4, 4) lidar -> global of this
        frame, the refined ego feature (B, 1, D) (replaces the queued one) and the predicted ego status (B, 1, 10)."""
        self.prev_confidence = det_confidence.detach()
        self.prev_instance_id = instance_id.detach()
        self.prev_T_global = T_global.detach().double()
        self.prev_ego_status = ego_status.detach()
        self.ego_feature_queue[-1] = ego_feature.detach()
