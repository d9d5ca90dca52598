"""The top-level config of a run: which model (built by its plugin), which data, how to train and test."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, Tuple


@dataclass(frozen=True)
class DataConfig:
    """Where the infos are and how batches are made.

    loader: 'infos' = image-free batches from the info records (ddeval.data.info_batches);
            'images' = the full camera Dataset (ddeval.data.dataset).
    batch_size: the global batch (all processes together); `torchrun` with W processes gives each
            batch_size / W of the sampler's batch slots (docs/training.md).
    sequences_split_num: training sequences per scene (the sequence sampler's chunks; reference 2).
    dataset: a ddeval.data.dataset.DatasetConfig for loader 'images' (None: defaults with `input_size`).
    """

    infos_dir: str = "data/infos"
    train_split: str = "train"
    test_split: str = "val"
    loader: Literal["infos", "images"] = "infos"
    batch_size: int = 8
    num_workers: int = 0
    input_size: Tuple[int, int] = (704, 256)  # W, H of the network input (images loader)
    sequences_split_num: int = 2
    dataset: Any = None


@dataclass(frozen=True)
class TrainConfig:
    """Optimiser, schedule and bookkeeping of `ddeval train` (iteration based)."""

    iterations: int = 1000
    lr: float = 1e-3
    weight_decay: float = 1e-3
    backbone_lr_mult: float = 0.5
    warmup_iters: int = 50
    warmup_ratio: float = 1.0 / 3
    min_lr_ratio: float = 1e-3
    grad_clip: float = 25.0
    amp: bool = True  # used on CUDA only
    amp_dtype: Literal["float16", "bfloat16"] = "float16"  # float16 uses a dynamic GradScaler
    seed: int = 0
    deterministic: bool = False
    checkpoint_interval: int = 500
    log_interval: int = 10
    max_nonfinite_steps: int = 5  # stop after this many skipped (NaN/Inf) steps in a row
    scale_lr_by_batch: bool = True  # lr is given for `base_batch_size` samples per step
    base_batch_size: int = 8


@dataclass(frozen=True)
class Experiment:
    """model: a plugin config dataclass with `build() -> ddeval.interfaces.Planner`."""

    model: Any
    name: str = "experiment"
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
