"""Ground-truth perception for the stage-2 planners (loader "gt_perception", docs/gt_perception.md): a batch's GT
boxes, tracking ids and polylines turned into exactly what stage 1 hands the planner, `HeadOutput`s of the detection
and map heads (last layer), plus the image features the planner reads (zero maps).

Detection: the heads' 11-d anchor state [x, y, z, log w, log l, log h, sin yaw, cos yaw, vx, vy, vz = 0] (box3d.py),
padded to the head's A instances (`valid` (B, A) marks the real ones, nearest first; beyond A the farthest are
cut); class logits +`CONFIDENT_LOGIT` at the box's class and -`CONFIDENT_LOGIT` elsewhere (padding -`CONFIDENT_LOGIT`
everywhere: sigmoid 4.5e-5, below every top-k and rescoring threshold), quality logits the same, instance ids = the
GT instances (-1: padding or a false box, never matched by the queue). Map: the polylines' P points flattened (the
map head's 2P state). Instance features: `GTInstanceEncoder`, a learnt class embedding + an MLP of the state, in the
heads' D (zeros for padding); anchor embeds: the heads' own anchor encoders on the states. Lidar frame, metres.
"""
from __future__ import annotations

from typing import Any, List, Mapping, Sequence, Tuple

import torch
from torch import nn

from ddeval.errors import InputError
from ddeval_plugins.sparse_perception.box3d import BOX_STATE_DIMS, encode_box_target
from ddeval_plugins.sparse_perception.head import HeadOutput, Sparse4DHead

#: The class logit of a real instance (sigmoid 0.99995) and, negated, of every other class and of padding.
CONFIDENT_LOGIT = 10.0
#: What the image features of the GT track are (recorded in meta.inputs.image_features).
IMAGE_FEATURES = "zeros"


class GTInstanceEncoder(nn.Module):
    """Instance features of GT instances: class embedding + Linear-ReLU-Linear-LayerNorm of the state; (B, A) labels
    (-1 = padding) and (B, A, S) states -> (B, A, D), zeros where `valid` is False."""

    def __init__(self, num_classes: int, state_dims: int, embed_dims: int):
        super().__init__()
        self.class_embed = nn.Embedding(num_classes, embed_dims)
        self.state_mlp = nn.Sequential(nn.Linear(state_dims, embed_dims), nn.ReLU(inplace=True),
                                       nn.Linear(embed_dims, embed_dims), nn.LayerNorm(embed_dims))

    def forward(self, labels: torch.Tensor, state: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        feature = self.class_embed(labels.clamp(min=0)) + self.state_mlp(state)
        return feature * valid[..., None].to(feature.dtype)


class GTPerception(nn.Module):
    """The learnt part of the GT track: one `GTInstanceEncoder` for boxes (`det`), one for polylines (`map`)."""

    def __init__(self, num_det_classes: int, num_map_classes: int, map_points: int, embed_dims: int):
        super().__init__()
        self.det = GTInstanceEncoder(num_det_classes, BOX_STATE_DIMS, embed_dims)
        self.map = GTInstanceEncoder(num_map_classes, 2 * map_points, embed_dims)
        self.map_points = map_points

    def heads(self, batch: Mapping[str, Any], det_head: Sparse4DHead, map_head: Sparse4DHead) -> Tuple[HeadOutput,
                                                                                                         HeadOutput]:
        """The detection and map `HeadOutput`s of a loader-"gt_perception" batch."""
        num_classes = self.det.class_embed.num_embeddings
        states = [box_state(b) for b in batch["percept_boxes"]]
        det = head_output(states, batch["percept_labels"], det_head.instance_bank.num_anchor, num_classes,
                          self.det, det_head.anchor_encoder, batch["percept_ids"])
        pts = [checked_polylines(p, self.map_points).flatten(1) for p in batch["percept_map_pts"]]
        mp = head_output(pts, batch["percept_map_labels"], map_head.instance_bank.num_anchor,
                         self.map.class_embed.num_embeddings, self.map, map_head.anchor_encoder, None)
        return det, mp


def box_state(boxes: torch.Tensor) -> torch.Tensor:
    """(n, 9) GT boxes [x, y, z, l, w, h, yaw, vx, vy] -> (n, 11) anchor states (log sizes in the same order,
    sin / cos yaw, vz = 0), the inverse of `box3d.decode_box` but for the dropped vz."""
    boxes = boxes.reshape(-1, 9).float()
    return torch.cat([encode_box_target(boxes), boxes.new_zeros(len(boxes), 1)], dim=-1)


def checked_polylines(points: torch.Tensor, num_points: int) -> torch.Tensor:
    """(k, P, 2) polylines with P = the map head's point count, or InputError."""
    if points.dim() != 3 or points.shape[1:] != (num_points, 2):
        raise InputError("GT-perception polylines 'percept_map_pts'", f"(k, {num_points}, 2) (the map head's points)",
                         f"shape {tuple(points.shape)}", f"set data.dataset.map_sample_num={num_points}")
    return points.float()


def pad_instances(values: Sequence[torch.Tensor], count: int,
                  fill: float = 0.0) -> Tuple[torch.Tensor, torch.Tensor]:
    """B tensors (n_i, ...) -> (B, count, ...) (the first `count` rows of each, the rest `fill`), valid (B, count)."""
    first = values[0]
    out = first.new_full((len(values), count) + tuple(first.shape[1:]), fill)
    valid = torch.zeros(len(values), count, dtype=torch.bool, device=first.device)
    for i, v in enumerate(values):
        n = min(len(v), count)
        out[i, :n], valid[i, :n] = v[:n], True
    return out, valid


def class_logits(labels: torch.Tensor, valid: torch.Tensor, num_classes: int) -> torch.Tensor:
    """(B, A) labels -> (B, A, C) logits: +CONFIDENT_LOGIT at the label of a valid instance, -CONFIDENT_LOGIT else."""
    hot = torch.nn.functional.one_hot(labels.clamp(min=0), num_classes).bool() & valid[..., None]
    return torch.where(hot, CONFIDENT_LOGIT, -CONFIDENT_LOGIT).float()


def head_output(states: List[torch.Tensor], labels: Sequence[torch.Tensor], count: int, num_classes: int,
                encoder: GTInstanceEncoder, anchor_encoder: nn.Module, ids: Any) -> HeadOutput:
    """The last-layer `HeadOutput` of B frames of GT instances (states (n_i, S), labels (n_i,), ids (n_i,) or None),
    padded to `count`; with ids also quality logits (det)."""
    state, valid = pad_instances(states, count)
    label, _ = pad_instances([torch.as_tensor(x).long().to(state.device) for x in labels], count, -1)
    logits = class_logits(label, valid, num_classes)
    feature = encoder(label, state, valid)
    embed = anchor_encoder(state) * valid[..., None].to(state.dtype)
    out = HeadOutput(classification=[logits], prediction=[state], quality=[None], instance_feature=feature,
                     anchor_embed=embed, valid=valid)
    if ids is not None:
        out.instance_id, _ = pad_instances([torch.as_tensor(x).long().to(state.device) for x in ids], count, -1)
        out.quality = [torch.where(valid, CONFIDENT_LOGIT, -CONFIDENT_LOGIT)[..., None].expand(-1, -1, 2).float()]
    return out


def gt_det_indices(gt_index: Sequence[torch.Tensor], count: int) -> List[Tuple[torch.Tensor, torch.Tensor]]:
    """Per sample the (slot, GT row) pairs of the GT track's detections (the motion targets' matching): the slots
    < `count` that hold a real GT box (not a false one) and the row of `gt_bboxes_3d` they are."""
    pairs = []
    for g in gt_index:
        g = torch.as_tensor(g).long()[:count]
        slots = torch.nonzero(g >= 0).flatten()
        pairs.append((slots, g[slots]))
    return pairs


def zero_feature_maps(batch_size: int, num_levels: int, num_cams: int, embed_dims: int, stride32_hw: Tuple[int, int],
                      device: torch.device) -> List[torch.Tensor]:
    """The GT track's image features: `num_levels` zero FPN maps (B, N_cam, D, h 2^k, w 2^k), the last of the
    stride-32 size (h, w) (what the ego feature encoder pools to 1 x 1)."""
    h, w = stride32_hw
    return [torch.zeros(batch_size, num_cams, embed_dims, h * 2 ** k, w * 2 ** k, device=device)
            for k in range(num_levels - 1, -1, -1)]


def centre_projection(batch_size: int, num_cams: int, image_wh: Tuple[float, float],
                      device: torch.device) -> Tuple[torch.Tensor, torch.Tensor]:
    """Camera matrices for zero maps: every point projects to the image centre at depth 1 (B, N_cam, 4, 4), and
    image_wh (B, N_cam, 2); the pooler then samples zeros wherever it looks, with no division by a zero depth."""
    proj = torch.zeros(batch_size, num_cams, 4, 4, device=device)
    proj[..., 0, 3], proj[..., 1, 3] = image_wh[0] / 2, image_wh[1] / 2
    proj[..., 2, 3] = proj[..., 3, 3] = 1.0
    wh = torch.tensor(image_wh, dtype=torch.float32, device=device).expand(batch_size, num_cams, 2).clone()
    return proj, wh
