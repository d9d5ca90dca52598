"""Index layout of the 11-d box anchor state and the 10-d decoded box (SparseDrive / Sparse4D convention).

Anchor / refined state, (..., 11), lidar frame, metres:
    X, Y, Z          box centre
    W, L, H          log of the sizes; W is the x-size before rotation (length along the heading), L the y-size (width)
    SIN_YAW, COS_YAW raw (unnormalised) sine and cosine of the heading, measured from +x towards +y
    VX, VY, VZ       velocity, metres / second

Decoded box, (..., 10): [x, y, z, w, l, h, yaw, vx, vy, vz] with exp'd sizes and yaw = atan2(sin, cos).
Quality vector, (..., 2): [centerness logit, yawness logit].
"""
from __future__ import annotations

import torch

X, Y, Z = 0, 1, 2
W, L, H = 3, 4, 5
SIN_YAW, COS_YAW = 6, 7
VX, VY, VZ = 8, 9, 10
YAW = 6  # in a decoded box
CNS, YNS = 0, 1
BOX_STATE_DIMS = 11
BOX_TARGET_DIMS = 10  # the regression target drops VZ


def encode_box_target(boxes: torch.Tensor) -> torch.Tensor:
    """Encode GT boxes into regression targets.

    Args:
        boxes: (N, 7 + V) decoded GT boxes [x, y, z, w, l, h, yaw, vx, vy, ...] in the lidar frame (metres, rad, m/s).

    Returns:
        (N, 8 + V) targets [x, y, z, log w, log l, log h, sin yaw, cos yaw, vx, vy, ...].
    """
    return torch.cat([boxes[..., :3], boxes[..., 3:6].log(), boxes[..., 6:7].sin(), boxes[..., 6:7].cos(),
                      boxes[..., 7:]], dim=-1)


def decode_box(state: torch.Tensor) -> torch.Tensor:
    """Decode (..., 11) anchor states into (..., 10) boxes [x, y, z, w, l, h, yaw, vx, vy, vz]."""
    yaw = torch.atan2(state[..., SIN_YAW], state[..., COS_YAW])
    return torch.cat([state[..., :3], state[..., 3:6].exp(), yaw[..., None], state[..., VX:]], dim=-1)
