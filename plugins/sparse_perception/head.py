"""Sparse4D-style decoder head (SparseDrive's detection and map heads): instance bank, anchor encoder, the ops of a
validated operation order, per-layer predictions, Hungarian-target losses over all layers, decoding.

Frames: anchors, key points, predictions and GT are in the current keyframe's LIDAR_TOP frame (metres).
Temporal state (the instance bank's cache) lives in the bank and carries over between calls; see
`Sparse4DHead.forward`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Literal, Mapping, Optional, Sequence

import numpy as np
import torch
from torch import nn

from .anchor_blocks import BoxAnchorEncoder, PointAnchorEncoder
from .blocks import graph_attention
from .box3d import BOX_TARGET_DIMS
from .decode import decode_detections, decode_map
from .decoder_layers import DecoderLayers, sparse4d_operation_order
from .instance_bank import InstanceBank, project_box_anchors, project_point_anchors
from .keypoints import BOX_FIX_SCALE, MAP_FIX_HEIGHT, MAP_GROUND_HEIGHT
from .layer_builders import det_layer_builders, map_layer_builders
from .losses import detection_loss, map_loss
from .targets import BoxTarget, PolylineTarget

Task = Literal["det", "map"]


@dataclass
class HeadOutput:
    """What `Sparse4DHead.forward` returns for one frame of B samples (A instances, D channels, C classes), lidar
    frame, metres; the per-layer lists have one entry per `refine` (decoder layer), the last is the final one.

    Attributes:
        classification: per layer (B, A, C) class logits.
        prediction: per layer (B, A, S) anchor states: det S = 11 [x, y, z, log w, log l, log h, sin yaw, cos yaw,
            vx, vy, vz]; map S = 40, the 20 (x, y) points of the polyline, flattened.
        quality: per layer (B, A, 2) centerness / yawness logits (det), None where the layer has none (map).
        instance_feature: (B, A, D) the last layer's instance features (stage 2's instance queries).
        anchor_embed: (B, A, D) the anchor encoder's embedding of the final (last refined) anchors,
            `anchor_encoder(prediction[-1])` (stage 2's positional embeds), as the reference exports it.
        time_interval: (B,) float seconds since the cached frame (the default interval when there is none).
        instance_id: (B, A) int64 tracking ids, eval mode only (None in training) unless the head's
            `ids_in_training` is set (stage 2's instance queue needs them in training too, as the reference).
        valid: (B, A) bool, which instances are real (the ground-truth-perception track pads to A; stage 2 then
            masks the others out of its attention), None = all (a camera perception's head).
    """

    classification: List[torch.Tensor] = field(default_factory=list)
    prediction: List[torch.Tensor] = field(default_factory=list)
    quality: List[Optional[torch.Tensor]] = field(default_factory=list)
    instance_feature: Optional[torch.Tensor] = None
    anchor_embed: Optional[torch.Tensor] = None
    time_interval: Optional[torch.Tensor] = None
    instance_id: Optional[torch.Tensor] = None
    valid: Optional[torch.Tensor] = None


class Sparse4DHead(nn.Module):
    """One Sparse4D decoder (SparseDrive's `Sparse4DHead`) for boxes (`task="det"`) or polylines (`task="map"`).

    Per frame (`forward`):
      1. `instance_bank.get`: instance features (B, A, D), anchors (B, A, S), the cached T instances projected into
         the current frame (or None) and the time interval (B,) seconds;
      2. the ops in `layers.operation_order`: `temp_gnn` (query = current instances, key / value = cached
         features, key_pos = embed of the cached anchors, after the single-frame layers `anchor_embed[:, :T]` of
         the refined anchors; with no cache it is a self-attention), `gnn` (self-attention, value = features),
         `norm`, `ffn`, `deformable` (DFA on the image features), `refine` (new anchors, class and quality logits);
      3. after the refine of layer `num_single_frame_decoder`: `instance_bank.update` (top A - T current
         instances behind the T cached ones, where the history is usable);
      4. the anchor embed is recomputed after every refine, the last included (nothing in the head reads the
         last one; it is the embed of the final anchors that stage 2 receives, as in the reference);
      5. `instance_bank.cache` (detached top-T for the next frame) and, in eval mode, instance ids.

    With `decouple_attn` (det) the attentions run at 2D on cat[feature, pos] through the shared `fc_before` /
    `fc_after`; otherwise (map) the positional embedding is added inside the attention.

    Args:
        task: "det" or "map" (which targets, loss and decoder to use).
        instance_bank: the head's `InstanceBank`. anchor_encoder: anchors (B, A, S) -> embeds (B, A, D).
        layers: `DecoderLayers` of the operation order. embed_dims: D.
        decouple_attn: det True, map False. num_single_frame_decoder: layers before the bank update (1).
        target: `BoxTarget` (det) or `PolylineTarget` (map). loss_kwargs: extra args of the layer loss.
        num_output: decoded instances per sample (det 300, map 100). score_threshold: of the instance ids (None).
    """

    #: Give instance ids in training mode too (stage 2 sets it; stage 1 does not need them).
    ids_in_training: bool = False

    def __init__(self, task: Task, instance_bank: InstanceBank, anchor_encoder: nn.Module, layers: DecoderLayers,
                 embed_dims: int, decouple_attn: bool, num_single_frame_decoder: int = 1, target: Any = None,
                 loss_kwargs: Optional[Mapping[str, Any]] = None, num_output: int = 300,
                 score_threshold: Optional[float] = None):
        super().__init__()
        if task not in ("det", "map"):
            raise ValueError(f"task must be 'det' or 'map', got {task!r}")
        self.task, self.embed_dims, self.num_single_frame_decoder = task, embed_dims, num_single_frame_decoder
        self.instance_bank, self.anchor_encoder, self.layers = instance_bank, anchor_encoder, layers
        self.decouple_attn = decouple_attn
        if decouple_attn:
            self.fc_before = nn.Linear(embed_dims, 2 * embed_dims, bias=False)
            self.fc_after = nn.Linear(2 * embed_dims, embed_dims, bias=False)
        else:
            self.fc_before = self.fc_after = None
        self.target = target if target is not None else (BoxTarget() if task == "det" else PolylineTarget())
        self.loss_kwargs = dict(loss_kwargs or {})
        self.num_output, self.score_threshold = num_output, score_threshold
        self.last_indices: Optional[List[Optional[Any]]] = None
        self.layer_indices: List[List[Optional[Any]]] = []
        self.layer_permutations: List[List[Optional[torch.Tensor]]] = []

    @property
    def num_layers(self) -> int:
        return self.layers.operation_order.count("refine")

    def _graph(self, layer: nn.Module, query, key, value, query_pos, key_pos) -> torch.Tensor:
        return graph_attention(layer, query, key, value, query_pos, key_pos, self.fc_before, self.fc_after)

    def forward(self, feature_maps: Sequence[torch.Tensor], metas: Mapping[str, Any]) -> HeadOutput:
        """Run the decoder on one frame.

        Args:
            feature_maps: L levels (B, N_cam, D, h_l, w_l).
            metas: `projection_mat` (B, N_cam, 4, 4) lidar -> augmented pixels, `image_wh` (B, N_cam, 2),
                `timestamp` (B,) float64 s, `T_global` / `T_global_inv` (B, 4, 4) lidar <-> global.

        Returns:
            a `HeadOutput` (per-layer classification / prediction / quality, the last layer's instance features and
            anchor embeds, the time interval, and instance ids in eval mode).
        """
        proj, wh = metas["projection_mat"], metas["image_wh"]
        b = proj.shape[0]
        timestamp = torch.as_tensor(metas["timestamp"], dtype=torch.float64, device=proj.device)
        T_global, T_global_inv = metas["T_global"], metas["T_global_inv"]
        bank = self.instance_bank
        feat, anchor, temp_feat, temp_anchor, dt = bank.get(b, timestamp, T_global, T_global_inv)
        embed = self.anchor_encoder(anchor)
        temp_embed = self.anchor_encoder(temp_anchor) if temp_anchor is not None else None
        out = HeadOutput(time_interval=dt)
        cls = None
        for op, layer in zip(self.layers.operation_order, self.layers):
            if op == "temp_gnn":
                feat = self._graph(layer, feat, temp_feat, temp_feat, embed, temp_embed)
            elif op == "gnn":
                feat = self._graph(layer, feat, None, feat, embed, None)
            elif op in ("norm", "ffn"):
                feat = layer(feat)
            elif op == "deformable":
                feat = layer(feat, anchor, embed, feature_maps, proj, wh)
            else:  # refine
                anchor, cls, quality = layer(feat, anchor, embed, dt)
                out.prediction.append(anchor)
                out.classification.append(cls)
                out.quality.append(quality)
                n = len(out.prediction)
                if n == self.num_single_frame_decoder:
                    feat, anchor = bank.update(feat, anchor, cls)
                embed = self.anchor_encoder(anchor)
                if n > self.num_single_frame_decoder and temp_embed is not None:
                    temp_embed = embed[:, :bank.num_temp_instances]
        out.instance_feature, out.anchor_embed = feat, embed
        bank.cache(feat, anchor, cls, timestamp, T_global)
        if not self.training or self.ids_in_training:
            out.instance_id = bank.get_instance_id(cls, self.score_threshold)
        return out

    def loss(self, output: HeadOutput, gt_labels: Sequence[torch.Tensor],
             gt_targets: Sequence[torch.Tensor]) -> Dict[str, torch.Tensor]:
        """Losses of every decoder layer (equal weights), with Hungarian targets per layer and sample.

        Args:
            output: from `forward`.
            gt_labels: B tensors (G_b,) long.
            gt_targets: det: B tensors (G_b, 9) [x, y, z, l, w, h, yaw, vx, vy] (lidar frame; index 3 is the size
                along the heading, the anchor's W); map: B tensors (G_b, 38, 20, 2) permuted polylines, metres.

        Returns:
            {"loss_{task}_{name}_{layer}": scalar}; det names cls, box, cns, yns; map names cls, line.
            Every layer's Hungarian indices stay in `self.layer_indices` (per layer, per sample (pred_idx, gt_idx)
            or None), the last layer's also in `self.last_indices` (stage 2's motion targets reuse them); the map
            head keeps each layer's target permutations in `self.layer_permutations` (per layer, per sample (n,)
            long into the GT orderings, in the indices' order, or None).
        """
        losses: Dict[str, torch.Tensor] = {}
        self.layer_indices, self.layer_permutations = [], []
        for i, (cls, pred, quality) in enumerate(zip(output.classification, output.prediction, output.quality)):
            if self.task == "det":
                cls_t, reg_t, reg_w, indices = self.target.sample(cls, pred[..., :BOX_TARGET_DIMS], gt_labels,
                                                                  gt_targets)
                parts = detection_loss(cls, pred, quality, cls_t, reg_t, reg_w, **self.loss_kwargs)
            else:
                cls_t, reg_t, reg_w, indices = self.target.sample(cls, pred, gt_labels, gt_targets)
                parts = map_loss(cls, pred, cls_t, reg_t, reg_w, **self.loss_kwargs)
            for name, value in parts.items():
                losses[f"loss_{self.task}_{name}_{i}"] = value
            self.layer_indices.append(indices)
            if self.task == "map":
                self.layer_permutations.append(self.target.last_permutations)
            self.last_indices = indices
        return losses

    @torch.no_grad()
    def decode(self, output: HeadOutput) -> List[Dict[str, torch.Tensor]]:
        """Last-layer results per sample (lidar frame): det `decode_detections` fields (boxes_3d (n, 10)
        [x, y, z, w, l, h, yaw, vx, vy, vz], scores_3d, labels_3d, cls_scores, instance_ids), map `decode_map`
        fields (vectors (n, 20, 2), scores, labels)."""
        cls, pred = output.classification[-1], output.prediction[-1]
        if self.task == "det":
            return decode_detections(cls, pred, output.quality[-1], output.instance_id, self.num_output)
        return decode_map(cls, pred, min(self.num_output, cls.shape[1] * cls.shape[2]))


def build_det_head(anchors: np.ndarray, embed_dims: int = 256, num_decoder: int = 6,
                   num_single_frame_decoder: int = 1, num_temp_instances: int = 600, num_groups: int = 8,
                   num_levels: int = 4, num_cams: int = 6, num_classes: int = 10,
                   encoder_dims: Sequence[int] = (128, 32, 32, 64), num_learnable_pts: int = 6,
                   fix_scale: Sequence[Sequence[float]] = BOX_FIX_SCALE, attn_drop: float = 0.15,
                   dropout: float = 0.1, num_output: int = 300) -> Sparse4DHead:
    """SparseDrive-S's `det_head` (defaults): anchors (A, 11) lidar-frame box states, decoupled attention,
    the first gnn + norm dropped, a fixed zero instance feature, learnable anchors."""
    if sum(encoder_dims) != embed_dims:
        raise ValueError(f"det encoder_dims {tuple(encoder_dims)} must sum to embed_dims {embed_dims}")
    bank = InstanceBank(anchors, embed_dims, num_temp_instances, project_box_anchors, feat_grad=False)
    builders = det_layer_builders(embed_dims, num_groups, num_levels, num_cams, num_classes, num_learnable_pts,
                                  fix_scale, attn_drop, dropout, decouple_attn=True)
    layers = DecoderLayers(sparse4d_operation_order(num_decoder, num_single_frame_decoder, first_gnn=False),
                           builders, "det_head.operation_order")
    return Sparse4DHead("det", bank, BoxAnchorEncoder(encoder_dims), layers, embed_dims, True,
                        num_single_frame_decoder, BoxTarget(), num_output=num_output)


def build_map_head(anchors: np.ndarray, embed_dims: int = 256, num_decoder: int = 6,
                   num_single_frame_decoder: int = 1, num_temp_instances: int = 0, num_groups: int = 8,
                   num_levels: int = 4, num_cams: int = 6, num_classes: int = 3, num_sample: int = 20,
                   num_learnable_pts: int = 3, fix_height: Sequence[float] = MAP_FIX_HEIGHT,
                   ground_height: float = MAP_GROUND_HEIGHT, attn_drop: float = 0.15, dropout: float = 0.1,
                   roi_size: Sequence[float] = (30.0, 60.0), num_output: int = 100) -> Sparse4DHead:
    """SparseDrive-S's stage-1 `map_head` (defaults): anchors (A, 20, 2) lidar-frame polylines, plain attention,
    the first gnn kept, a learnable instance feature, no temporal instances (33 in stage 2)."""
    bank = InstanceBank(anchors, embed_dims, num_temp_instances, project_point_anchors, feat_grad=True)
    builders = map_layer_builders(embed_dims, num_groups, num_levels, num_cams, num_classes, num_sample,
                                  num_learnable_pts, fix_height, ground_height, attn_drop, dropout)
    layers = DecoderLayers(sparse4d_operation_order(num_decoder, num_single_frame_decoder, first_gnn=True),
                           builders, "map_head.operation_order")
    roi = (float(roi_size[0]), float(roi_size[1]))
    return Sparse4DHead("map", bank, PointAnchorEncoder(embed_dims, num_sample), layers, embed_dims, False,
                        num_single_frame_decoder, PolylineTarget(num_sample, roi),
                        loss_kwargs={"roi_size": roi}, num_output=num_output)
