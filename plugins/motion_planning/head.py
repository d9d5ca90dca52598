"""SparseDrive's parallel motion planner head: agent / ego queries attend to their history, to the top detections
and to the top map elements, then predict agent motion modes, ego plans per command and the ego status.

Frames: everything is in the current keyframe's LIDAR_TOP frame (x right, y forward), metres, 0.5 s per step;
trajectories are per-step displacements. Module names below the head follow the reference checkpoint keys
(`head.motion_plan_head.*` in `shared/reference/checkpoints/sparsedrive_small_stage2.json`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, List, Mapping, Optional, Sequence

import numpy as np
import torch
from torch import nn

from ddeval.errors import InputError
from ddeval.profiling import section
from ddeval_plugins.sparse_perception.blocks import graph_attention
from ddeval_plugins.sparse_perception.head import HeadOutput
from ddeval_plugins.sparse_perception.instance_bank import topk_gather

from .instance_queue import InstanceQueue, QueueOutput
from .layers import build_motion_layers, motion_operation_order
from .mode_queries import anchor_tensor, mode_encoder, motion_mode_query, plan_mode_query


@dataclass
class MotionPlanOutput:
    """`MotionPlanningHead.forward` for one frame of B samples, A detections, K agent modes, 3 x K_e ego modes.

    Attributes (per-refine lists, the last is the final one):
        motion_classification: (B, A, K) logits. motion_prediction: (B, A, K, T, 2) per-step displacements.
        plan_classification: (B, 1, 3 K_e) logits ordered [command 0 x K_e, 1, 2].
        plan_prediction: (B, 1, 3 K_e, T_e, 2) per-step displacements. plan_status: (B, 1, 10) ego status.
        period: (B, A) tracked frames per detection; ego_period (B, 1).
        agent_keys / agent_key_embeds: (B, S, D) what the agents and ego attended to (the top `num_det`
            detections and this frame's ego query, with their anchor embeds; S = num_det + 1, the ego last).
        map_keys / map_key_embeds: (B, M, D) the top `num_map` map instances. plan_query: (B, 1, 3 K_e, D) the
            last refine's plan query (mode queries + the refined ego feature and embed). A later planning branch
            (DiffusionDrive's decoder) attends to these instead of selecting them again.
        queue: the instance queue's `QueueOutput` of this frame (queued features, projected anchors, key mask).
        agent_key_mask / map_key_mask: (B, S) / (B, M) bool key padding masks (True = not a real instance) of the
            agent and map keys when the perception marks its instances (`HeadOutput.valid`, the GT track), else None.
    """

    motion_classification: List[torch.Tensor] = field(default_factory=list)
    motion_prediction: List[torch.Tensor] = field(default_factory=list)
    plan_classification: List[torch.Tensor] = field(default_factory=list)
    plan_prediction: List[torch.Tensor] = field(default_factory=list)
    plan_status: List[torch.Tensor] = field(default_factory=list)
    period: Optional[torch.Tensor] = None
    ego_period: Optional[torch.Tensor] = None
    agent_keys: Optional[torch.Tensor] = None
    agent_key_embeds: Optional[torch.Tensor] = None
    map_keys: Optional[torch.Tensor] = None
    map_key_embeds: Optional[torch.Tensor] = None
    plan_query: Optional[torch.Tensor] = None
    queue: Optional[QueueOutput] = None
    agent_key_mask: Optional[torch.Tensor] = None
    map_key_mask: Optional[torch.Tensor] = None


def selected_key_mask(valid: Optional[torch.Tensor], conf: torch.Tensor, k: int,
                      extra: int = 0) -> Optional[torch.Tensor]:
    """Key padding mask (B, k + extra) of the top-k of `conf` (B, A) under `valid` (B, A) bool (None: no mask): True
    where the selected instance is padding; `extra` always-real keys (the ego) follow. A row with no real key at all
    is left unmasked (attention needs one key; it then sees the zero padding features, as a camera perception's
    low-score instances)."""
    if valid is None:
        return None
    _, (sel,) = topk_gather(conf, k, valid.float())
    mask = torch.cat([sel < 0.5, sel.new_zeros(sel.shape[0], extra, dtype=torch.bool)], dim=1)
    return mask & ~mask.all(dim=1, keepdim=True)


class MotionPlanningHead(nn.Module):
    """The motion planner (spec/model.md §2).

    Args:
        motion_anchor: (C, K, T, 2) agent-frame cumulative anchors per detection class.
        plan_anchor: (3, K_e, T_e, 2) lidar-frame cumulative ego anchors per command.
        instance_queue: the `InstanceQueue`. layers: `build_motion_layers(...)`. embed_dims: D.
        num_det: detections the agents and ego attend to (50). num_map: map elements (10).
    """

    def __init__(self, motion_anchor: np.ndarray, plan_anchor: np.ndarray, instance_queue: InstanceQueue,
                 layers: nn.ModuleList, embed_dims: int = 256, num_det: int = 50, num_map: int = 10):
        super().__init__()
        self.motion_anchor = anchor_tensor(motion_anchor)
        self.plan_anchor = anchor_tensor(plan_anchor)
        self.instance_queue, self.layers = instance_queue, layers
        self.fc_before = nn.Linear(embed_dims, 2 * embed_dims, bias=False)
        self.fc_after = nn.Linear(2 * embed_dims, embed_dims, bias=False)
        self.motion_anchor_encoder = mode_encoder(embed_dims)
        self.plan_anchor_encoder = mode_encoder(embed_dims)
        self.embed_dims, self.num_det, self.num_map = embed_dims, num_det, num_map
        self.fut_mode, self.fut_ts = self.motion_anchor.shape[1:3]
        self.ego_fut_mode, self.ego_fut_ts = self.plan_anchor.shape[1:3]

    def reset(self) -> None:
        """Forget the queues."""
        self.instance_queue.reset()

    def _graph(self, layer: nn.Module, query, key, value, query_pos, key_pos, **kwargs) -> torch.Tensor:
        return graph_attention(layer, query, key, value, query_pos, key_pos, self.fc_before, self.fc_after, **kwargs)

    def forward(self, det: HeadOutput, map_out: HeadOutput, feature_maps: Sequence[torch.Tensor],
                metas: Mapping[str, Any], anchor_encoder: nn.Module,
                mask: Optional[torch.Tensor]) -> MotionPlanOutput:
        """One frame.

        Args:
            det, map_out: the detection / map heads' outputs of this frame (det with instance ids).
            feature_maps: FPN levels (B, N_cam, D, h, w); the last (stride 32) of camera 0 makes the ego query.
            metas: `T_global` (B, 4, 4) lidar -> global, `T_global_inv`; `ego_status` (B, 10) when the queue
                reads the CAN bus (`InstanceQueue.reads_ego_status`).
            anchor_encoder: the detection head's box encoder (ego and queued anchors share it).
            mask: (B,) bool, the detection bank's "history usable" (None without history).
        """
        if det.instance_id is None:
            raise InputError("motion planner detection output", "instance ids (det head `ids_in_training`)",
                             "none", "build the planner with SparseDrivePlanner, which turns them on")
        feat, embed = det.instance_feature, det.anchor_embed
        det_logits, det_boxes = det.classification[-1], det.prediction[-1]
        det_conf = det_logits.sigmoid().max(dim=-1).values
        _, (feat_sel, embed_sel) = topk_gather(det_conf, self.num_det, feat, embed)
        map_conf = map_out.classification[-1].sigmoid().max(dim=-1).values
        _, (map_sel, map_embed_sel) = topk_gather(map_conf, self.num_map, map_out.instance_feature,
                                                  map_out.anchor_embed)
        agent_mask = selected_key_mask(det.valid, det_conf, self.num_det, extra=1)
        map_mask = selected_key_mask(map_out.valid, map_conf, self.num_map)
        b, a, d = feat.shape
        q = self.instance_queue.get(feat, det_boxes, det.instance_id, feature_maps[-1][:, 0], metas["T_global_inv"],
                                    mask, metas.get("ego_status"))
        ego_embed = anchor_encoder(q.ego_anchor)
        temp_feat, temp_embed = q.temp_feature.flatten(0, 1), anchor_encoder(q.temp_anchor).flatten(0, 1)
        temp_mask = q.temp_mask.flatten(0, 1)
        motion_q = motion_mode_query(self.motion_anchor_encoder, self.motion_anchor, det_logits, det_boxes)
        plan_q = plan_mode_query(self.plan_anchor_encoder, self.plan_anchor, b)
        feat_sel, embed_sel = torch.cat([feat_sel, q.ego_feature], 1), torch.cat([embed_sel, ego_embed], 1)
        feat, embed = torch.cat([feat, q.ego_feature], 1), torch.cat([embed, ego_embed], 1)
        out = MotionPlanOutput(agent_keys=feat_sel, agent_key_embeds=embed_sel, map_keys=map_sel,
                               map_key_embeds=map_embed_sel, queue=q, agent_key_mask=agent_mask,
                               map_key_mask=map_mask)
        with section("interaction"):
            for op, layer in zip(self.layers.operation_order, self.layers):
                if op == "temp_gnn":
                    feat = self._graph(layer, feat.flatten(0, 1)[:, None], temp_feat, temp_feat,
                                       embed.flatten(0, 1)[:, None], temp_embed, key_padding_mask=temp_mask)
                    feat = feat.reshape(b, a + 1, d)
                elif op == "gnn":
                    feat = self._graph(layer, feat, feat_sel, feat_sel, embed, embed_sel, key_padding_mask=agent_mask)
                elif op == "cross_gnn":
                    feat = layer(feat, map_sel, None, query_pos=embed, key_pos=map_embed_sel,
                                 key_padding_mask=map_mask)
                elif op in ("norm", "ffn"):
                    feat = layer(feat)
                else:  # refine
                    h = feat + embed
                    out.plan_query = plan_q + h[:, a:, None]
                    preds = layer(motion_q + h[:, :a, None], out.plan_query, feat[:, a:], embed[:, a:])
                    for lst, p in zip((out.motion_classification, out.motion_prediction, out.plan_classification,
                                       out.plan_prediction, out.plan_status), preds):
                        lst.append(p)
        self.instance_queue.cache(det_conf, det.instance_id, metas["T_global"], feat[:, a:], out.plan_status[-1])
        out.period, out.ego_period = self.instance_queue.period, self.instance_queue.ego_period
        return out


def build_motion_plan_head(motion_anchor: np.ndarray, plan_anchor: np.ndarray, embed_dims: int = 256,
                           num_heads: int = 8, dropout: float = 0.1, num_layers: int = 3, queue_length: int = 4,
                           tracking_threshold: float = 0.2, feature_map_scale=(8, 22), num_det: int = 50,
                           num_map: int = 10, operation_order: Optional[Sequence[str]] = None,
                           ego_anchor_speed: str = "predicted", ego_status_embed: bool = False) -> MotionPlanningHead:
    """SparseDrive-S's `motion_plan_head` (defaults); anchors already shape-checked (see `mode_queries`)."""
    fut_mode, fut_ts = motion_anchor.shape[1:3]
    ego_fut_mode, ego_fut_ts = plan_anchor.shape[1:3]
    order = motion_operation_order(num_layers) if operation_order is None else operation_order
    layers = build_motion_layers(order, embed_dims=embed_dims, num_heads=num_heads, dropout=dropout, fut_ts=fut_ts,
                                 fut_mode=fut_mode, ego_fut_ts=ego_fut_ts, ego_fut_mode=ego_fut_mode)
    queue = InstanceQueue(embed_dims, queue_length, tracking_threshold, feature_map_scale,
                          ego_anchor_speed=ego_anchor_speed, ego_status_embed=ego_status_embed)
    return MotionPlanningHead(motion_anchor, plan_anchor, queue, layers, embed_dims, num_det, num_map)
