"""The ground-truth-perception loader (``data.loader="gt_perception"``): per frame the GT boxes and polylines a
perfect stage 1 would hand the planner, with the planner's targets, and no image.

Items are those of :class:`ddeval.data.dataset.NuScenesE2EDataset` without images (``with_images=False``: targets,
poses, ego status, command) plus the perception fields below, after :mod:`ddeval.data.perception_noise`
(``data.perception_noise``; all zero = the clean track). Lidar frame of the keyframe, metres:

======================  =============================================================================================
gt_perception           True (the batch flag, ``ddeval.interfaces.GT_PERCEPTION``)
percept_boxes           float32 (n, 9) [x, y, z, l, w, h, yaw, vx, vy]: the GT boxes inside the detection range
                        (``dataset.range_m``, classes and lidar-point filters of the detection targets), nearest first
percept_labels          int64 (n,) detection class index
percept_ids             int64 (n,) tracking id = the GT instance (``instance_inds``, one per instance token), -1 for
                        a false box
percept_gt_index        int64 (n,) row of ``gt_bboxes_3d`` each box is (-1: a false box); a training target (the
                        motion targets' matching), hidden at test time
percept_map_pts         float32 (k, P, 2) the GT polylines, P = ``dataset.map_sample_num`` points
percept_map_labels      int64 (k,) map class index (ped_crossing, divider, boundary)
======================  =============================================================================================

Time and memory are linear in the split (one record per frame, read on demand).
"""
from __future__ import annotations

from dataclasses import replace
from typing import Any, Dict, List

import numpy as np
import torch
from torch.utils.data import Dataset

from ddeval.data.collate import collate
from ddeval.data.dataset import DatasetConfig, NuScenesE2EDataset
from ddeval.data.perception_noise import PerceptionNoise, noise_rng, perturb_boxes, perturb_polylines
from ddeval.interfaces import GT_PERCEPTION

#: The perception fields of an item (all lists of B variable-size tensors in a batch).
PERCEPTION_FIELDS = ("percept_boxes", "percept_labels", "percept_ids", "percept_gt_index", "percept_map_pts",
                     "percept_map_labels")


class GTPerceptionDataset(Dataset):
    """The GT-perception items of one info file (keys: an index or the training sampler's :class:`SampleKey`)."""

    def __init__(self, infos: Any, config: DatasetConfig, noise: PerceptionNoise, train: bool, seed: int = 0):
        cfg = replace(config, with_images=False, with_depth=False, photometric=False, map_permute=False,
                      with_fut_boxes=False)
        self.base = NuScenesE2EDataset(infos, cfg, train=train, seed=seed)
        self.noise, self.range_m = noise, float(cfg.range_m)
        self.infos, self.scene_id, self.groups = self.base.infos, self.base.scene_id, self.base.groups

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, key: Any) -> Dict[str, Any]:
        item = self.base[key]
        rng = noise_rng(self.noise, item["index"], self.base._key(key).aug_seed)
        item.update(perception_fields(item, self.noise, rng, self.range_m))
        return item

    @staticmethod
    def collate(items: List[Dict[str, Any]]) -> Dict[str, Any]:
        """:func:`ddeval.data.collate.collate` plus the batch flag."""
        out = collate(items)
        out[GT_PERCEPTION] = True
        return out


def perception_fields(item: Dict[str, Any], noise: PerceptionNoise, rng: np.random.Generator,
                      range_m: float) -> Dict[str, torch.Tensor]:
    """The ``percept_*`` fields of one item (its GT boxes / ids / map GT, perturbed by ``noise``)."""
    boxes, labels, ids, gt_index = perturb_boxes(item["gt_bboxes_3d"].numpy(), item["gt_labels_3d"].numpy(),
                                                 item["instance_ids"].numpy(), noise, rng, range_m)
    pts, map_labels, _ = perturb_polylines(item["gt_map_pts"].numpy(), item["gt_map_labels"].numpy(), noise, rng)
    return {"percept_boxes": torch.from_numpy(boxes.astype(np.float32)), "percept_labels": torch.from_numpy(labels),
            "percept_ids": torch.from_numpy(ids), "percept_gt_index": torch.from_numpy(gt_index),
            "percept_map_pts": torch.from_numpy(pts.astype(np.float32)),
            "percept_map_labels": torch.from_numpy(map_labels)}


def perception_record(noise: PerceptionNoise, image_features: str = "zeros") -> Dict[str, Any]:
    """What ``meta.inputs`` records of the track: ``perception`` "ground_truth", the noise settings and what the
    image features are."""
    return {"perception": "ground_truth", "perception_noise": noise.to_dict(), "image_features": image_features}

