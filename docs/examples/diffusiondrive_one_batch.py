"""Run DiffusionDrive (a converted checkpoint, or a freshly built model) on one frame given as plain arrays.

    # a converted release (ddeval convert-checkpoint --from diffusiondrive ... --out ckpt/diffusiondrive.pt)
    python docs/examples/diffusiondrive_one_batch.py --config configs/diffusiondrive_small_stage2.py \\
        --checkpoint ckpt/diffusiondrive.pt
    # a freshly built tiny model (random weights; what tests/test_diffusion_example.py runs)
    python docs/examples/diffusiondrive_one_batch.py --config configs/tiny_stage2_diffusion.py

The arrays here are made up (`demo_arrays`: random images, six cameras looking outward, identity pose); replace
them by a real frame's. `frame_batch` turns them into the batch the model reads (the images loader's fields);
`plan_frame` resets the model (a new scene), runs it and returns the plan. Frames: LIDAR_TOP of the keyframe
(x right, y forward, z up), metres; trajectories are absolute waypoints 0.5 s apart.
"""
from __future__ import annotations

import argparse
import math
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np
import torch

from ddeval.config import load_config
from ddeval.data.transforms import normalize_image
from ddeval.engine import checkpoint as ck
from ddeval.engine.convert_checkpoint import build_for_conversion
from ddeval.engine.inputs import restricted_batch


def load_model(config: str, checkpoint: Optional[str] = None,
               overrides: Sequence[str] = ()) -> Tuple[torch.nn.Module, Tuple[int, int]]:
    """The config's model in eval mode (with `checkpoint`: built without its pretrained / anchor files, then the
    weights loaded strictly) and the input size (W, H) the images must have."""
    exp = load_config(config, list(overrides))
    if checkpoint is None:
        model = exp.model.build()
    else:
        model = build_for_conversion(exp.model)  # the checkpoint holds the backbone and the anchors
        ck.load_model_strict(model, ck.model_state_from(ck.load_checkpoint(checkpoint), checkpoint), checkpoint)
    return model.eval(), tuple(exp.data.input_size)


def frame_batch(images: np.ndarray, projection_mat: np.ndarray, lidar2global: np.ndarray, timestamp: float,
                ego_status: np.ndarray, command: int, noise: Optional[np.ndarray] = None) -> Dict[str, Any]:
    """One frame as a batch of one sample.

    Args:
        images: (6, H, W, 3) uint8 BGR camera images already at the model's input size (W, H), in the cameras'
            order (CAM_FRONT, CAM_FRONT_RIGHT, CAM_FRONT_LEFT, CAM_BACK, CAM_BACK_LEFT, CAM_BACK_RIGHT).
        projection_mat: (6, 4, 4) lidar -> pixel of those images (intrinsics @ lidar -> camera).
        lidar2global: (4, 4) the keyframe's lidar -> global pose (metres).
        timestamp: seconds (the temporal banks keep frames less than 2 s apart).
        ego_status: (10,) the CAN-bus ego status (spec §0.5), the target of the status branch (and an input with
            `ego_anchor_speed="can_bus"`).
        command: 0 right, 1 left, 2 straight.
        noise: (N, 6, 2) the start noise in normalised units (N = `model.motion_plan_head.num_modes`); None: drawn
            from the model's generator.
    """
    img = np.stack([normalize_image(im.astype(np.float32)) for im in images]).transpose(0, 3, 1, 2)
    h, w = images.shape[1:3]
    pose = torch.as_tensor(lidar2global, dtype=torch.float64)[None]
    batch = {"img": torch.from_numpy(np.ascontiguousarray(img))[None],
             "projection_mat": torch.as_tensor(projection_mat, dtype=torch.float32)[None],
             "image_wh": torch.tensor([[float(w), float(h)]] * len(images))[None],
             "timestamp": torch.tensor([timestamp], dtype=torch.float64), "T_global": pose,
             "T_global_inv": torch.linalg.inv(pose), "command": torch.tensor([command]),
             "ego_status": torch.as_tensor(ego_status, dtype=torch.float32)[None]}
    if noise is not None:
        batch["plan_noise"] = torch.as_tensor(noise, dtype=torch.float32)[None]
    return batch


def demo_arrays(input_size: Tuple[int, int], seed: int = 0) -> Dict[str, Any]:
    """Made-up arrays of `frame_batch`: random images, six pinhole cameras (f = W / 2) at the lidar looking
    outward every 60 degrees, identity pose, 5 m/s forward, command straight."""
    w, h = input_size
    rng = np.random.default_rng(seed)
    k = np.array([[w / 2, 0, w / 2, 0], [0, w / 2, h / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    proj = []
    for c in range(6):
        a = c * math.pi / 3  # camera c looks along (sin a, cos a) in the lidar's xy plane
        rot = np.eye(4)
        rot[:3, :3] = [[math.cos(a), -math.sin(a), 0], [0, 0, -1], [math.sin(a), math.cos(a), 0]]
        proj.append(k @ rot)
    status = np.zeros(10)
    status[6] = 5.0  # longitudinal speed
    return {"images": rng.integers(0, 256, (6, h, w, 3), dtype=np.uint8), "projection_mat": np.stack(proj),
            "lidar2global": np.eye(4), "timestamp": 0.0, "ego_status": status, "command": 2}


@torch.no_grad()
def plan_frame(model: torch.nn.Module, batch: Dict[str, Any]) -> Dict[str, torch.Tensor]:
    """The model's plan of a new scene's first frame: plan (6, 2), candidates (N, 6, 2), scores (N,), the noise
    used (N, 6, 2)."""
    model.reset()
    pred = model(restricted_batch(batch, model))  # what the model declares it reads, as in `ddeval test`
    return {"plan": pred.plan.plan[0], "candidates": pred.plan.candidates[0], "scores": pred.plan.scores[0],
            "noise": pred.plan.extras["noise"][0]}


def main(argv: Optional[Sequence[str]] = None) -> Dict[str, torch.Tensor]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/tiny_stage2_diffusion.py")
    p.add_argument("--checkpoint", default=None, help="a ddeval weights / checkpoint file (default: fresh weights)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    p.add_argument("--noise-seed", type=int, default=0, help="seed of the start noise passed in")
    args = p.parse_args(argv)
    torch.manual_seed(0)  # the fresh weights, when no checkpoint is given
    model, size = load_model(args.config, args.checkpoint, args.set)
    n = model.motion_plan_head.num_modes
    noise = np.random.default_rng(args.noise_seed).standard_normal((n, 6, 2))
    out = plan_frame(model, frame_batch(**demo_arrays(size), noise=noise))
    np.set_printoptions(precision=2, suppress=True)
    print(f"plan (6 waypoints, m):\n{out['plan'].numpy()}\nscores of the {n} modes: {out['scores'].numpy()}")
    return out


if __name__ == "__main__":
    main()
