"""Frames for `ddeval benchmark`: real ones from a `create-data` folder, or synthetic ones of the configured size.

A frame is one batch as the loaders give it (B samples, 6 cameras each for a camera model). Synthetic frames carry
every field of both loaders (``ddeval.interfaces.BATCH_FIELDS`` and the camera fields): random normalised images
(B, 6, 3, H, W), six ideal cameras around the ego at the nuScenes yaws with the nuScenes focal length scaled to the
input width, identity poses, timestamps 0.5 s apart, the "straight" command and a zero ego status. The pure-PyTorch
model's work does not depend on the pixel values or on how many key points fall inside the images, so their times
are those of real frames of the same size (the benchmark says which it ran on).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Dict, Iterator, Tuple

import torch

from ddeval.engine.loaders import build_source, check_split, infer_loader, scene_batches

#: viewing yaw (deg, counter-clockwise from the lidar's +y = forward) of the cameras in the project's order:
#: FRONT, FRONT_RIGHT, FRONT_LEFT, BACK, BACK_LEFT, BACK_RIGHT
CAMERA_YAWS_DEG = (0.0, -55.0, 55.0, 180.0, 110.0, -110.0)
#: nuScenes' focal length over image width (1266 px / 1600 px for the front camera)
FOCAL_OVER_WIDTH = 0.79
#: frame period of the synthetic stream (s): the keyframe rate of nuScenes
FRAME_PERIOD_S = 0.5


def camera_projections(width: int, height: int) -> torch.Tensor:
    """(6, 4, 4) lidar -> pixel projections of ideal cameras at the origin (x right, y forward, z up -> camera x
    right, y down, z along the view), focal FOCAL_OVER_WIDTH x width, principal point at the image centre."""
    f = FOCAL_OVER_WIDTH * width
    k = torch.tensor([[f, 0, width / 2, 0], [0, f, height / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    mats = []
    for yaw in CAMERA_YAWS_DEG:
        a = math.radians(yaw)
        rot = torch.eye(4)
        rot[:3, :3] = torch.tensor([[math.cos(a), math.sin(a), 0.0], [0.0, 0.0, -1.0],
                                    [-math.sin(a), math.cos(a), 0.0]])
        mats.append(k @ rot)
    return torch.stack(mats)


def synthetic_frame(batch_size: int, input_wh: Tuple[int, int], index: int, seed: int = 0) -> Dict[str, Any]:
    """Frame ``index`` (timestamp index x FRAME_PERIOD_S) of a synthetic stream, B = batch_size samples of
    input_wh = (W, H) cameras; the images are the same for every index (drawn from ``seed``)."""
    w, h = input_wh
    b = batch_size
    g = torch.Generator().manual_seed(seed)
    eye = torch.eye(4, dtype=torch.float64).expand(b, 4, 4).clone()
    command = torch.full((b,), 2, dtype=torch.long)
    return {"img": torch.randn(b, len(CAMERA_YAWS_DEG), 3, h, w, generator=g),
            "projection_mat": camera_projections(w, h).expand(b, -1, -1, -1).clone(),
            "image_wh": torch.tensor([float(w), float(h)]).expand(b, len(CAMERA_YAWS_DEG), 2).clone(),
            "timestamp": torch.full((b,), index * FRAME_PERIOD_S, dtype=torch.float64),
            "T_global": eye, "T_global_inv": eye.clone(),
            "token": [f"synthetic-{index}-{i}" for i in range(b)], "index": torch.arange(b) + index * b,
            "new_sequence": torch.full((b,), index == 0), "command": command,
            "ego_fut_cmd": torch.nn.functional.one_hot(command, 3).float(), "ego_status": torch.zeros(b, 10),
            "ego_fut_trajs": torch.zeros(b, 6, 2), "ego_fut_masks": torch.ones(b, 6),
            "ego_hist_trajs": torch.zeros(b, 2, 2), "ego_hist_masks": torch.ones(b, 2)}


def synthetic_stream(batch_size: int, input_wh: Tuple[int, int], seed: int = 0) -> Iterator[Tuple[Dict, bool]]:
    """(frame, starts a scene) forever: one synthetic scene (images drawn once, timestamps advancing)."""
    base = synthetic_frame(batch_size, input_wh, 0, seed)
    index = 0
    while True:
        frame = dict(base, timestamp=base["timestamp"] + index * FRAME_PERIOD_S,
                     new_sequence=torch.full((batch_size,), index == 0))
        yield frame, index == 0
        index += 1


def real_stream(experiment: Any, data_dir: str, split: str, batch_size: int) -> Iterator[Tuple[Dict, bool]]:
    """(batch, starts a scene) over the split's scenes in time order, batches within a scene (as `ddeval test`),
    starting over when the split ends."""
    data = dataclasses.replace(experiment.data, infos_dir=data_dir, batch_size=batch_size, num_workers=0)
    check_split(data, split, data_dir)
    source = build_source(data, split, train=False)
    batches = scene_batches(source, batch_size, 0, 1)
    scene_of = [str(i["scene_token"]) for i in source.infos]
    while True:
        current = None
        for indices, batch in zip(batches, infer_loader(source, batches)):
            new_scene = scene_of[indices[0]] != current
            current = scene_of[indices[0]]
            yield batch, new_scene
