"""Image-free batches straight from the info records: ego status, command, ego history and the GT ego future.

This is what the sensor-free planners (constant velocity, GT oracle, ego-status MLP) read; it never opens an image.
Fields, shapes and frames are those of `ddeval.interfaces.BATCH_FIELDS` (the camera loader uses the same names).
"""
from __future__ import annotations

from typing import Dict, List, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from ddeval.data.info_file import require_fields
from ddeval.data.targets import lidar2global
from ddeval.geometry import apply_transform

HISTORY_STEPS = 2


def ego_history(infos: Sequence[dict], steps: int = HISTORY_STEPS) -> Dict[str, np.ndarray]:
    """Past lidar-origin positions of every sample in its own lidar frame.

    infos: time-sorted records. Returns ``ego_hist_trajs`` (N, steps, 2) metres, oldest first (-1.0 s, -0.5 s), and
    ``ego_hist_masks`` (N, steps); positions before the scene start are masked (and zero).
    """
    n = len(infos)
    poses = [lidar2global(i) for i in infos]
    hist = np.zeros((n, steps, 2))
    mask = np.zeros((n, steps))
    for k in range(n):
        to_current = np.linalg.inv(poses[k])
        for j in range(1, steps + 1):
            p = k - j
            if p < 0 or infos[p]["scene_token"] != infos[k]["scene_token"]:
                break
            hist[k, steps - j] = apply_transform(to_current, poses[p][:3, 3])[:2]
            mask[k, steps - j] = 1.0
    return {"ego_hist_trajs": hist, "ego_hist_masks": mask}


#: The info fields the items are made of (the history from the poses of the same scene's earlier records).
FIELDS = ("token", "scene_token", "gt_ego_fut_trajs", "gt_ego_fut_cmd", "gt_ego_fut_masks", "ego_status",
          "lidar2ego_translation", "lidar2ego_rotation", "ego2global_translation", "ego2global_rotation")


class InfoBatches(Dataset):
    """One item per info record (time-sorted), as float32 tensors; `collate` stacks them."""

    def __init__(self, infos: Sequence[dict]):
        self.infos = list(infos)
        require_fields(self.infos, FIELDS, "the info batches (loader 'infos')")
        fut = np.stack([np.asarray(i["gt_ego_fut_trajs"], np.float64) for i in self.infos]).reshape(-1, 6, 2)
        cmd = np.stack([np.asarray(i["gt_ego_fut_cmd"], np.float64) for i in self.infos]).reshape(-1, 3)
        self.arrays = {
            "ego_status": np.stack([np.asarray(i["ego_status"], np.float64) for i in self.infos]).reshape(-1, 10),
            "command": np.argmax(cmd, axis=1).astype(np.int64),
            "ego_fut_cmd": cmd,
            "ego_fut_trajs": np.cumsum(fut, axis=1),  # stored per-step displacements -> absolute waypoints
            "ego_fut_masks": np.stack([np.asarray(i["gt_ego_fut_masks"], np.float64) for i in self.infos]),
            **ego_history(self.infos),
        }

    def __len__(self) -> int:
        return len(self.infos)

    def __getitem__(self, index: int) -> Dict[str, object]:
        item: Dict[str, object] = {"token": self.infos[index]["token"]}
        for key, values in self.arrays.items():
            dtype = torch.int64 if values.dtype == np.int64 else torch.float32
            item[key] = torch.as_tensor(values[index], dtype=dtype)
        return item

    @staticmethod
    def collate(items: List[Dict[str, object]]) -> Dict[str, object]:
        out: Dict[str, object] = {"token": [it["token"] for it in items]}
        for key in items[0]:
            if key != "token":
                out[key] = torch.stack([it[key] for it in items])  # type: ignore[misc]
        return out
