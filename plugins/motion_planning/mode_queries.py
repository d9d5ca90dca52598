"""Motion and plan mode anchors (k-means files, shape-checked) and the mode queries built from their last waypoint.

Frames: motion anchors are cumulative (x, y) positions in each agent's frame (heading along +x), rotated into the
lidar frame by the agent's yaw; plan anchors are cumulative ego positions in the lidar frame (x right, y forward),
ordered by command (0 right, 1 left, 2 straight). Metres; 0.5 s per step.
"""
from __future__ import annotations

import math
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from ddeval.anchors.io import load_anchors
from ddeval.errors import InputError
from ddeval_plugins.sparse_perception.blocks import linear_relu_ln
from ddeval_plugins.sparse_perception.box3d import COS_YAW, SIN_YAW

NUM_COMMANDS = 3


def sine_embedding(pos: torch.Tensor, hidden_dim: int = 256) -> torch.Tensor:
    """DAB-DETR sine embedding of (..., 2) points in metres -> (..., hidden_dim), [embed(y), embed(x)].

    For each coordinate c: a_i = 2 pi c / 10000^(2 floor(i / 2) / (hidden_dim / 2)), i < hidden_dim / 2, and the
    embedding is [sin a_0, cos a_1, sin a_2, cos a_3, ...].
    """
    half = hidden_dim // 2
    i = torch.arange(half, dtype=torch.float32, device=pos.device)
    dim_t = 10000 ** (2 * torch.div(i, 2, rounding_mode="floor") / half)

    def embed(c: torch.Tensor) -> torch.Tensor:
        a = (c * 2 * math.pi)[..., None] / dim_t
        return torch.stack([a[..., 0::2].sin(), a[..., 1::2].cos()], dim=-1).flatten(-2)

    return torch.cat([embed(pos[..., 1]), embed(pos[..., 0])], dim=-1)


def agent_to_lidar(trajs: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """Rotate agent-frame points (B, A, M, T, 2) by +yaw of the box states (B, A, 11) (yaw = atan2(sin, cos));
    no translation."""
    yaw = torch.atan2(boxes[..., SIN_YAW], boxes[..., COS_YAW])
    c, s = yaw.cos()[..., None, None], yaw.sin()[..., None, None]
    x, y = trajs[..., 0], trajs[..., 1]
    return torch.stack([c * x - s * y, s * x + c * y], dim=-1)


def mode_encoder(embed_dims: int) -> nn.Sequential:
    """[Linear, ReLU, LayerNorm] + Linear (the reference's `motion_anchor_encoder` / `plan_anchor_encoder`)."""
    return nn.Sequential(*linear_relu_ln(embed_dims, 1, 1), nn.Linear(embed_dims, embed_dims))


def check_anchor_shape(anchors: np.ndarray, expected: Tuple[int, ...], what: str) -> np.ndarray:
    """`anchors` as float64 if its shape is `expected`, else InputError naming both shapes."""
    anchors = np.asarray(anchors, dtype=np.float64)
    if tuple(anchors.shape) != tuple(expected):
        raise InputError(what, f"shape {tuple(expected)}", f"shape {tuple(anchors.shape)}",
                         "build the anchors for this config with `ddeval kmeans` (same classes, modes and steps)")
    if not np.isfinite(anchors).all():
        raise InputError(what, "finite values", "NaN or inf", "rebuild the anchor file with `ddeval kmeans`")
    return anchors


def init_motion_anchors(num_classes: int, num_modes: int, steps: int, dt: float = 0.5) -> np.ndarray:
    """(C, K, T, 2) agent-frame anchors without a k-means file (tiny / test runs): per mode a constant-speed arc
    along +x, speeds 0 .. 10 m/s and turn rates -0.3 .. 0.3 rad/s spread over the modes; the same for every class."""
    k = np.arange(num_modes)
    speed = np.where(k == 0, 0.0, 10.0 * k / max(num_modes - 1, 1))
    turn = np.linspace(-0.3, 0.3, num_modes) if num_modes > 1 else np.zeros(1)
    t = np.arange(1, steps + 1) * dt
    heading = turn[:, None] * t
    step = np.stack([np.cos(heading), np.sin(heading)], -1) * (speed[:, None, None] * dt)
    return np.broadcast_to(np.cumsum(step, axis=1), (num_classes, num_modes, steps, 2)).copy()


def init_plan_anchors(num_modes: int, steps: int, dt: float = 0.5) -> np.ndarray:
    """(3, K, T, 2) lidar-frame ego anchors without a k-means file: per command (right, left, straight) K arcs
    heading +y at speeds 2 .. 12 m/s, turning right (-0.4 rad/s), left (+0.4) or not."""
    speed = np.linspace(2.0, 12.0, num_modes)
    t = np.arange(1, steps + 1) * dt
    out = np.zeros((NUM_COMMANDS, num_modes, steps, 2))
    for cmd, rate in enumerate((-0.4, 0.4, 0.0)):
        heading = np.pi / 2 + rate * t
        step = np.stack([np.cos(heading), np.sin(heading)], -1)[None] * (speed[:, None, None] * dt)
        out[cmd] = np.cumsum(step, axis=1)
    return out


def load_mode_anchors(path: Optional[str], kind: str, expected: Tuple[int, ...],
                      make: Any) -> Tuple[np.ndarray, Dict[str, Any]]:
    """Anchors of `kind` ("motion" / "plan") from a `ddeval kmeans` file (or generated when `path` is None), checked
    against the config's `expected` shape; also returns their metadata for the checkpoint."""
    if path is None:
        arr, meta = make(), {"kind": kind, "source": "generated (no anchor file)"}
    else:
        af = load_anchors(path, expect_kind=kind)
        arr = af.anchors
        meta = {k: af.meta.get(k) for k in ("kind", "k", "shape", "source", "source_sha256", "seed", "frame")
                if k in af.meta}
        meta["path"] = af.path
    return check_anchor_shape(arr, expected, f"{kind} anchors{'' if path is None else f' {path}'}"), meta


def motion_mode_query(encoder: nn.Module, motion_anchor: torch.Tensor, cls_logits: torch.Tensor,
                      boxes: torch.Tensor) -> torch.Tensor:
    """Q_mot (B, A, K, D): the anchors (C, K, T, 2) of each detection's argmax class, rotated to the lidar frame by
    its detached box (B, A, 11), last waypoint sine-embedded and encoded; cls_logits (B, A, C)."""
    anchor = agent_to_lidar(motion_anchor[cls_logits.argmax(dim=-1)], boxes.detach())
    return encoder(sine_embedding(anchor[..., -1, :], encoder[0].in_features))


def plan_mode_query(encoder: nn.Module, plan_anchor: torch.Tensor, batch_size: int) -> torch.Tensor:
    """Q_plan (B, 1, 3 K, D) from the plan anchors (3, K, T, 2), ordered [command 0 x K modes, 1, 2]."""
    q = encoder(sine_embedding(plan_anchor[..., -1, :], encoder[0].in_features))
    return q.flatten(0, 1)[None, None].expand(batch_size, 1, -1, -1)


def expected_motion_shape(num_classes: int, modes: int, steps: int) -> Tuple[int, int, int, int]:
    """(C, K, T, 2) of the motion anchors."""
    return (num_classes, modes, steps, 2)


def expected_plan_shape(modes: int, steps: int) -> Tuple[int, int, int, int]:
    """(3, K, T, 2) of the plan anchors."""
    return (NUM_COMMANDS, modes, steps, 2)


def anchor_tensor(arr: "np.ndarray | Sequence") -> nn.Parameter:
    """A frozen float32 parameter (the reference stores its anchors as non-trainable parameters)."""
    return nn.Parameter(torch.as_tensor(np.asarray(arr), dtype=torch.float32), requires_grad=False)
