"""Stage 1 of SparseDrive / DiffusionDrive: sparse perception (3-D detection + online map + dense depth).

`SparsePerception` is a `ddeval.interfaces.DrivingModel` with tasks ("detection", "map") (("detection",) without a
map head) and **no planning head**: stage 1 does not plan. In training mode `model(batch)` is `loss(batch)`; in
eval mode it is `infer(batch)`, one `Prediction` per frame with `detection` (lidar-frame boxes
[x, y, z, l, w, h, yaw, vx, vy] + names) and `map` (polylines), which `ddeval test` writes to a predictions file
without plans and `ddeval score` scores for detection and map. `perceive(batch)` gives the raw, typed outputs
(`PerceptionOutput`: feature maps and the heads' `HeadOutput`s), what a stage-2 model consumes in the same call;
`predict(batch)` the decoded per-sample dicts.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, List, Mapping, Optional

import torch

from ddeval.errors import InputError
from ddeval.profiling import section
from ddeval.interfaces import Detections, DrivingModel, InputSpec, MapPolylines, Prediction
from ddeval.vocab import DETECTION_CLASSES, MAP_CLASSES

from .depth import DenseDepthNet
from .head import HeadOutput, Sparse4DHead
from .neck import FPN, GridMask
from .resnet import ResNet


META_KEYS = ("projection_mat", "image_wh", "timestamp", "T_global", "T_global_inv")
#: Batch fields passed on in the metas when present (the CAN-bus ego status for a planner that reads it).
OPTIONAL_META_KEYS = ("ego_status",)


@dataclass
class PerceptionOutput:
    """`SparsePerception.perceive` for one frame of B samples.

    Attributes:
        feature_maps: FPN levels (B, N_cam, D, H / s, W / s), s = 4, 8, 16, 32.
        det: the detection head's `HeadOutput` (A = detection anchors).
        map: the map head's `HeadOutput`, None without a map head.
    """

    feature_maps: List[torch.Tensor]
    det: HeadOutput
    map: Optional[HeadOutput] = None

class SparsePerception(DrivingModel):
    """Backbone + FPN (+ GridMask in training) + dense depth branch + detection head + map head.

    Batch fields read (ddeval.data.dataset, collated): `img` (B, N_cam, 3, H, W) normalised RGB,
    `projection_mat` (B, N_cam, 4, 4) lidar -> augmented pixels, `image_wh` (B, N_cam, 2), `timestamp` (B,)
    float64 s, `T_global` / `T_global_inv` (B, 4, 4); for `loss` also `gt_bboxes_3d` / `gt_labels_3d`,
    `gt_map_pts` / `gt_map_labels` (lists of B tensors), `gt_depth` (list over strides of (B, N_cam, h, w)),
    `focal` (B, N_cam).

    Temporal state: the detection head's instance bank keeps the previous frame's top instances between calls
    (training streams sequences slot by slot, inference runs whole scenes with batch 1); history is used where
    |dt| <= 2 s, as in the reference (a change of batch size resets it). `reset()` forgets it.

    Args:
        backbone: ResNet returning 4 levels. neck: FPN to D channels. det_head, map_head: `Sparse4DHead`s.
        depth_net: `DenseDepthNet` or None. grid_mask: `GridMask` or None.
        anchor_metadata: JSON-able description of the anchors used (stored in checkpoints).
    """

    inputs = InputSpec(camera=True)
    backbone_prefixes = ("backbone.",)

    def __init__(self, backbone: ResNet, neck: FPN, det_head: Sparse4DHead, map_head: Optional[Sparse4DHead],
                 depth_net: Optional[DenseDepthNet] = None, grid_mask: Optional[GridMask] = None,
                 anchor_metadata: Optional[Dict[str, Any]] = None):
        super().__init__()
        self.backbone, self.neck = backbone, neck
        self.det_head, self.map_head = det_head, map_head
        self.depth_net, self.grid_mask = depth_net, grid_mask
        self.anchor_metadata = anchor_metadata or {}

    @property
    def tasks(self) -> tuple:  # type: ignore[override]
        """("detection", "map"), or ("detection",) without a map head."""
        return ("detection", "map") if self.map_head is not None else ("detection",)

    def reset(self) -> None:
        """Forget the temporal state of both heads."""
        for head in (self.det_head, self.map_head):
            if head is not None:
                head.instance_bank.reset()

    def extract_feat(self, img: torch.Tensor) -> List[torch.Tensor]:
        """img (B, N_cam, 3, H, W) -> FPN levels (B, N_cam, D, H / s, W / s), s = 4, 8, 16, 32.
        GridMask (one mask for the whole batch) runs in training only."""
        if img.dim() != 5:
            raise InputError("batch['img']", "(B, N_cam, 3, H, W)", str(tuple(img.shape)))
        b, n = img.shape[:2]
        x = img.flatten(0, 1)
        if self.grid_mask is not None and self.training:
            x = self.grid_mask(x)
        feats = self.neck(self.backbone(x))
        return [f.unflatten(0, (b, n)) for f in feats]

    @staticmethod
    def metas(batch: Mapping[str, Any]) -> Dict[str, Any]:
        missing = [k for k in META_KEYS if k not in batch]
        if missing:
            raise InputError("SparsePerception batch", f"fields {list(META_KEYS)} (data.loader='images')",
                             f"missing {missing}", "train / test with DataConfig(loader='images')")
        return {k: batch[k] for k in META_KEYS + OPTIONAL_META_KEYS if k in batch}

    def perceive(self, batch: Mapping[str, Any]) -> PerceptionOutput:
        """Run the network on one frame per sample: FPN levels and both heads' outputs (temporal banks advance)."""
        feature_maps = self.extract_feat(batch["img"])
        metas = self.metas(batch)
        det = self.det_head(feature_maps, metas)
        mp = self.map_head(feature_maps, metas) if self.map_head is not None else None
        return PerceptionOutput(feature_maps, det, mp)

    def loss(self, batch: Mapping[str, Any]) -> Dict[str, torch.Tensor]:
        """Stage-1 losses, all to be summed: det (every layer: cls, box, cns, yns), map (every layer: cls, line)
        and depth (`loss_depth`, weight 0.2 inside `DenseDepthNet`)."""
        return self.perception_losses(self.perceive(batch), batch)

    def perception_losses(self, out: PerceptionOutput, batch: Mapping[str, Any]) -> Dict[str, torch.Tensor]:
        """The stage-1 losses of `loss` from an existing `perceive` output (stage 2 adds its own to them)."""
        losses = self.det_head.loss(out.det, batch["gt_labels_3d"], batch["gt_bboxes_3d"])
        if self.map_head is not None:
            losses.update(self.map_head.loss(out.map, batch["gt_map_labels"], batch["gt_map_pts"]))
        if self.depth_net is not None:
            if "gt_depth" not in batch:
                raise InputError("batch['gt_depth']", "train-mode depth targets (DatasetConfig.with_depth)",
                                 "no such field", "build the dataset with train=True, with_depth=True")
            n = len(self.depth_net.depth_layers)
            preds = self.depth_net(out.feature_maps[:n], batch.get("focal"))
            losses["loss_depth"] = self.depth_net.loss(preds, batch["gt_depth"][:n])
        return losses

    @torch.no_grad()
    def predict(self, batch: Mapping[str, Any]) -> List[Dict[str, Any]]:
        """Decoded perception per sample, lidar frame: `token`, `boxes_3d` (n, 10) [x, y, z, w, l, h, yaw, vx, vy,
        vz], `scores_3d`, `labels_3d`, `cls_scores`, `instance_ids` (det, top 300), and `vectors` (m, 20, 2),
        `map_scores`, `map_labels` (map, top 100). Call in eval mode for instance ids."""
        return self.decode_perception(self.perceive(batch), batch)

    def decode_perception(self, out: PerceptionOutput, batch: Mapping[str, Any]) -> List[Dict[str, Any]]:
        """What `predict` returns, from an existing `perceive` output."""
        with section("decode detection + map"):
            dets = self.det_head.decode(out.det)
            maps = self.map_head.decode(out.map) if self.map_head is not None else [{} for _ in dets]
            tokens = batch.get("token", [None] * len(dets))
            results = []
            for token, d, m in zip(tokens, dets, maps):
                r: Dict[str, Any] = {"token": token, **d}
                if m:
                    r.update({"vectors": m["vectors"], "map_scores": m["scores"], "map_labels": m["labels"]})
                results.append(r)
        return results

    @torch.no_grad()
    def infer(self, batch: Mapping[str, Any]) -> Prediction:
        """One frame per sample -> `Prediction(detection=B Detections, map=B MapPolylines or None)`, lidar frame.

        The decoded box's index 3 (the anchor's W) is the extent along the heading, i.e. nuScenes l, and index 4 is
        nuScenes w, which is exactly the [x, y, z, l, w, h, yaw, vx, vy] layout of the GT boxes and of
        `lidar_boxes_to_submission`: the first 9 columns pass through unchanged (vz is dropped).
        """
        return self.perception_prediction(self.predict(batch))

    def perception_prediction(self, decoded: List[Dict[str, Any]]) -> Prediction:
        """The `Prediction` (detection, map) of `decode_perception` results."""
        detection = [Detections(r["boxes_3d"][:, :9].double(), r["scores_3d"],
                                [DETECTION_CLASSES[int(k)] for k in r["labels_3d"].tolist()]) for r in decoded]
        maps = None
        if self.map_head is not None:
            maps = [MapPolylines(r["vectors"].double(), r["map_scores"],
                                 [MAP_CLASSES[int(k)] for k in r["map_labels"].tolist()]) for r in decoded]
        return Prediction(detection=detection, map=maps)

    def num_parameters(self, trainable_only: bool = False) -> Dict[str, int]:
        """Parameter counts per part and in total."""
        parts = {"backbone": self.backbone, "neck": self.neck, "det_head": self.det_head,
                 "map_head": self.map_head, "depth_net": self.depth_net}
        counts = {k: sum(p.numel() for p in m.parameters() if p.requires_grad or not trainable_only)
                  for k, m in parts.items() if m is not None}
        counts["total"] = sum(counts.values())
        return counts

