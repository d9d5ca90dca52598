"""Run the reference-size DiffusionDrive on one frame from a checkpoint converted with `ddeval convert-checkpoint`
and print what a user comparing it with another implementation reads: the plan's 3 command rows, the decoder calls
and their timestep labels, the motion head's raw per-slot outputs and the decoded queue (`model.raw_outputs`).

    python docs/examples/reference_size_extras.py --work /dev/shm/dd_extras

With no released file at hand, the mmcv-style input is made from the released model's manifest
(`shared/reference/checkpoints/diffusiondrive_small_stage2.json`: its 1,434 keys and shapes): deterministic values
(seeded normals scaled by 1 / sqrt(fan-in), norm weights 1 and biases 0, BatchNorm statistics 0 / 1, generated
det / map / motion / plan anchors and the fixed ego anchor), so the forward pass is finite. The frame is
`diffusiondrive_one_batch.demo_arrays` (random images, six outward cameras, identity pose, command straight).
"""
from __future__ import annotations

import argparse
import json
import math
import os
from collections import OrderedDict
from typing import Dict, Optional, Sequence

import numpy as np
import torch

from ddeval.cli import main as ddeval_main
from ddeval_plugins.motion_planning.instance_queue import EGO_ANCHOR
from ddeval_plugins.motion_planning.mode_queries import init_motion_anchors, init_plan_anchors
from ddeval_plugins.sparse_perception.configs import init_det_anchors, init_map_anchors

try:  # run as a script (docs/examples on sys.path) or imported from the repository root
    from diffusiondrive_one_batch import demo_arrays, frame_batch, load_model
except ImportError:  # pragma: no cover
    from docs.examples.diffusiondrive_one_batch import demo_arrays, frame_batch, load_model

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
MANIFEST = os.path.join(ROOT, "tests", "data", "reference_checkpoints", "diffusiondrive_small_stage2.json")
CONFIG = os.path.join(ROOT, "configs", "diffusiondrive_small_stage2.py")
#: The released tensors that hold anchors, with the values given to them here (shapes from the manifest).
ANCHORS = {
    "head.det_head.instance_bank.anchor": lambda: init_det_anchors(900),
    "head.map_head.instance_bank.anchor": lambda: init_map_anchors(100, 20).reshape(100, 40),
    "head.motion_plan_head.motion_anchor": lambda: init_motion_anchors(10, 6, 12),
    "head.motion_plan_head.plan_anchor": lambda: init_plan_anchors(6, 6),
    "head.motion_plan_head.instance_queue.ego_anchor": lambda: np.asarray(EGO_ANCHOR)[None],
}


def manifest_value(key: str, shape: Sequence[int], g: torch.Generator) -> torch.Tensor:
    """A deterministic, finite value for one released tensor (see the module docstring)."""
    if key in ANCHORS:
        return torch.as_tensor(ANCHORS[key](), dtype=torch.float32).reshape(shape)
    if key.endswith("num_batches_tracked"):
        return torch.zeros(shape, dtype=torch.int64)
    if key.endswith("running_var") or (len(shape) == 1 and key.endswith(".weight")):
        return torch.ones(shape)
    if key.endswith("running_mean") or len(shape) <= 1:
        return torch.zeros(shape)
    return torch.randn(shape, generator=g) / math.sqrt(float(np.prod(shape[1:])))


def manifest_state(seed: int = 0) -> "OrderedDict[str, torch.Tensor]":
    """The released state dict's keys (in order) and shapes with `manifest_value`s."""
    manifest = json.load(open(MANIFEST))
    shapes = {**manifest["params"], **manifest["buffers"]}
    g = torch.Generator().manual_seed(seed)
    return OrderedDict((k, manifest_value(k, shapes[k], g)) for k in manifest["state_dict_key_order"])


def summary(pred) -> Dict[str, object]:
    """The checkable extras of one frame's `Prediction`, as plain numbers and shapes."""
    plan, raw = pred.plan.extras, pred.extras["raw"]
    return {"all_candidates": list(plan["all_candidates"].shape), "all_scores": list(plan["all_scores"].shape),
            "rows_equal": [bool(torch.equal(plan["all_candidates"][0, r], pred.plan.candidates[0])) for r in range(3)],
            "decoder_calls": plan["decoder_calls"].tolist(), "timestep_labels": plan["timestep_labels"].tolist(),
            "finite": bool(torch.isfinite(plan["all_candidates"]).all()),
            "raw": {k: list(v.shape) for k, v in raw.items()}, "ego_queue_box": raw["queue_boxes"][0, -1, 0].tolist()}


def main(argv: Optional[Sequence[str]] = None) -> Dict[str, object]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", default="/dev/shm/dd_extras", help="folder for the ~370 MB .pth and converted .pt")
    args = p.parse_args(argv)
    os.makedirs(args.work, exist_ok=True)
    src, out = os.path.join(args.work, "dd_from_manifest.pth"), os.path.join(args.work, "dd_from_manifest.pt")
    torch.save({"meta": {"source": "made from the manifest"}, "state_dict": manifest_state()}, src)
    code = ddeval_main(["convert-checkpoint", "--from", "diffusiondrive", src, "--config", CONFIG, "--out", out,
                        "--overwrite"])
    if code:
        raise SystemExit(code)
    model, size = load_model(CONFIG, out, ["model.raw_outputs=True"])
    model.reset()
    noise = np.random.default_rng(0).standard_normal((model.motion_plan_head.num_modes, 6, 2))
    with torch.no_grad():
        pred = model(frame_batch(**demo_arrays(size), noise=noise))
    result = summary(pred)
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
