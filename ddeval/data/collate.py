"""Batch items of :class:`ddeval.data.dataset.NuScenesE2EDataset` (``DataLoader(..., collate_fn=collate)``).

Fixed-shape fields are stacked into tensors with a leading batch dimension B (images (B, 6, 3, H, W), projection
(B, 6, 4, 4), timestamps float64 (B,), ...); per-stride depth maps become a list of (B, 6, h, w); variable-length
targets (boxes, labels, instance ids, agent futures, map GT, fut_boxes) stay lists of B tensors; strings, dicts
and other bookkeeping stay lists.
"""
from __future__ import annotations

from typing import Any, Dict, List, Sequence

import torch

from ddeval.errors import InputError

#: Fields stacked along a new batch dimension.
STACK_KEYS = ("img", "projection_mat", "image_wh", "cam_intrinsic", "focal", "T_global", "T_global_inv",
              "ego_status", "ego_fut_trajs", "ego_fut_masks", "ego_fut_cmd", "command")
#: Python scalars turned into 1-D tensors (dtype).
SCALAR_KEYS = {"timestamp": torch.float64, "new_sequence": torch.bool, "index": torch.int64,
               "sampler_step": torch.int64}
#: Fields that are a list over strides of per-sample tensors: stacked per stride.
MULTISCALE_KEYS = ("gt_depth",)


def collate(samples: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
    """Collate B items into one batch dict (see the module docstring)."""
    if not samples:
        raise InputError("collate", "at least one sample", "an empty list")
    keys = list(samples[0])
    for s in samples[1:]:
        if list(s) != keys:
            raise InputError("collate", f"samples with the same fields {keys}", f"{list(s)}",
                             "use one dataset (and one train/test mode) per batch")
    out: Dict[str, Any] = {}
    for key in keys:
        values: List[Any] = [s[key] for s in samples]
        if key in STACK_KEYS:
            out[key] = torch.stack(values)
        elif key in SCALAR_KEYS:
            out[key] = torch.tensor(values, dtype=SCALAR_KEYS[key])
        elif key in MULTISCALE_KEYS:
            out[key] = [torch.stack([v[j] for v in values]) for j in range(len(values[0]))]
        else:
            out[key] = values
    return out
