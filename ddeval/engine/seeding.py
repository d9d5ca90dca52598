"""The one home of seeding: every RNG at once, and the per-scene seed of inference."""
from __future__ import annotations

import hashlib
import random

import numpy as np
import torch


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (all devices)."""
    random.seed(seed)
    np.random.seed(seed % (1 << 32))
    torch.manual_seed(seed)


def scene_seed(seed: int, scene_token: str) -> int:
    """The RNG seed of one scene at inference: a pure function of the config seed and the scene, so a stochastic
    model draws the same numbers for a scene on any rank of any number of processes."""
    digest = hashlib.sha256(f"{int(seed)}:{scene_token}".encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF
