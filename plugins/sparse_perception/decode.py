"""Decoding head outputs into boxes (nuScenes submission fields, lidar frame) and map polylines."""
from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence

import torch

from .box3d import CNS, decode_box
from ddeval.vocab import DEFAULT_ATTRIBUTE, DETECTION_CLASSES



@torch.no_grad()
def decode_detections(cls_logits: torch.Tensor, boxes: torch.Tensor, quality: Optional[torch.Tensor] = None,
                      instance_id: Optional[torch.Tensor] = None, num_output: int = 300,
                      score_threshold: Optional[float] = None) -> List[Dict[str, torch.Tensor]]:
    """Top boxes of the last decoder layer.

    With instance ids (SparseDrive's det head), each instance keeps its best class; otherwise the top-k runs
    over (instance, class) pairs. Scores are then multiplied by sigmoid(centerness) and re-sorted.

    Args:
        cls_logits: (B, A, C). boxes: (B, A, 11) states. quality: (B, A, 2) or None. instance_id: (B, A) or None.

    Returns:
        Per sample: boxes_3d (n, 10) [x, y, z, w, l, h, yaw, vx, vy, vz] lidar frame, scores_3d (n,),
        labels_3d (n,), cls_scores (n,) before centerness (with quality), instance_ids (n,) (with ids), indices (n,)
        the decoded instances' rows in the head's A (stage 2 picks their motion forecasts with them).
    """
    scores = cls_logits.sigmoid()
    b, a, c = scores.shape
    if instance_id is not None:
        scores, labels = scores.max(dim=-1)
        top, idx = scores.topk(min(num_output, a), dim=1)
        inst, labels = idx, labels.gather(1, idx)
    else:
        top, idx = scores.flatten(1).topk(min(num_output, a * c), dim=1)
        inst, labels = idx // c, idx % c
    raw = top.clone()
    if quality is not None:
        top = top * quality[..., CNS].gather(1, inst).sigmoid()
        top, order = top.sort(dim=1, descending=True)
        inst, labels, raw = inst.gather(1, order), labels.gather(1, order), raw.gather(1, order)
    results = []
    for i in range(b):
        keep = torch.ones_like(top[i], dtype=torch.bool) if score_threshold is None else raw[i] >= score_threshold
        res = {"boxes_3d": decode_box(boxes[i, inst[i][keep]]).cpu(), "scores_3d": top[i][keep].cpu(),
               "labels_3d": labels[i][keep].cpu(), "indices": inst[i][keep].cpu()}
        if quality is not None:
            res["cls_scores"] = raw[i][keep].cpu()
        if instance_id is not None:
            res["instance_ids"] = instance_id[i, inst[i][keep]].cpu()
        results.append(res)
    return results


def attribute_name(name: str, speed: float) -> str:
    """nuScenes attribute from class and planar speed (m/s), with the reference's 0.2 m/s rule."""
    if speed > 0.2:
        if name in ("car", "construction_vehicle", "bus", "truck", "trailer"):
            return "vehicle.moving"
        if name in ("bicycle", "motorcycle"):
            return "cycle.with_rider"
        return DEFAULT_ATTRIBUTE[name]
    if name == "pedestrian":
        return "pedestrian.standing"
    if name == "bus":
        return "vehicle.stopped"
    return DEFAULT_ATTRIBUTE[name]


def to_nuscenes_boxes(decoded: Dict[str, torch.Tensor], sample_token: str,
                      class_names: Sequence[str] = DETECTION_CLASSES) -> List[dict]:
    """nuScenes detection-submission records for one sample, still in the **lidar frame**.

    translation [x, y, z] m; size [width, length, height] (nuScenes w, l, h: our index 4, 3, 5); rotation the
    quaternion [w, x, y, z] of the yaw about +z; velocity [vx, vy] m/s. The lidar -> global change of
    translation, rotation and velocity is left to the caller (ddeval.geometry owns frame changes).
    """
    out = []
    for box, score, label in zip(decoded["boxes_3d"].tolist(), decoded["scores_3d"].tolist(),
                                 decoded["labels_3d"].tolist()):
        name = class_names[int(label)]
        yaw, vx, vy = box[6], box[7], box[8]
        out.append({"sample_token": sample_token, "translation": box[:3], "size": [box[4], box[3], box[5]],
                    "rotation": [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)], "velocity": [vx, vy],
                    "detection_name": name, "detection_score": float(score),
                    "attribute_name": attribute_name(name, math.hypot(vx, vy))})
    return out


@torch.no_grad()
def decode_map(cls_logits: torch.Tensor, pts: torch.Tensor, num_output: Optional[int] = None,
               score_threshold: Optional[float] = None, coords_dim: int = 2) -> List[Dict[str, torch.Tensor]]:
    """Top (instance, class) pairs of the last map layer (top-A by default, A = number of anchors).

    Args:
        cls_logits: (B, A, C). pts: (B, A, 2S) metres, lidar frame.

    Returns:
        Per sample: vectors (n, S, 2) metres, scores (n,), labels (n,).
    """
    b, a, c = cls_logits.shape
    scores, idx = cls_logits.sigmoid().flatten(1).topk(num_output or a, dim=1)
    pts = pts.reshape(b, a, -1, coords_dim)
    results = []
    for i in range(b):
        keep = torch.ones_like(scores[i], dtype=torch.bool) if score_threshold is None else scores[i] >= score_threshold
        results.append({"vectors": pts[i, idx[i][keep] // c].cpu(), "scores": scores[i][keep].cpu(),
                        "labels": (idx[i][keep] % c).cpu()})
    return results
