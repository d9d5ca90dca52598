"""The top-level config of a run: which model (built by its plugin), which data, how to train and test."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, List, Literal, Optional, Tuple

from ddeval.config import in_range, non_negative, positive
from ddeval.data.perception_noise import PerceptionNoise


@dataclass(frozen=True)
class DataConfig:
    """Where the infos are and how batches are made.

    loader: 'infos' = image-free batches from the info records (ddeval.data.info_batches);
            'images' = the full camera Dataset (ddeval.data.dataset);
            'features' = a stage-2 model's cached perception outputs (`ddeval cache-features`,
            ddeval.data.feature_cache): only the planner trains / runs, perception stays at the cached stage-1
            weights (docs/stage2.md);
            'gt_perception' = the ground-truth-perception track of a stage-2 model (ddeval.data.gt_perception): the
            planner trains / runs on the GT boxes, ids and polylines, no images (docs/gt_perception.md).
    perception_noise: a ddeval.data.perception_noise.PerceptionNoise, the seeded noise of loader 'gt_perception'
            (all zero: the clean track), e.g. --set data.perception_noise.position_m=0.5.
    features_dir: the `ddeval cache-features --out` folder (its <split>/ subfolders) for loader 'features'.
    batch_size: the global batch (all processes together); `torchrun` with W processes gives each
            batch_size / W of the sampler's batch slots (docs/training.md).
    sequences_split_num: training sequences per scene (the sequence sampler's chunks; reference 2).
    dataset: a ddeval.data.dataset.DatasetConfig for loader 'images' (None: defaults with `input_size`).
    """

    infos_dir: str = "data/infos"
    train_split: str = "train"
    test_split: str = "val"
    loader: Literal["infos", "images", "features", "gt_perception"] = "infos"
    batch_size: int = 8
    num_workers: int = 0
    input_size: Tuple[int, int] = (704, 256)  # W, H of the network input (images loader)
    sequences_split_num: int = 2
    dataset: Any = None
    features_dir: Optional[str] = None
    perception_noise: PerceptionNoise = field(default_factory=PerceptionNoise)

    def validate(self) -> List[str]:
        """Out-of-range values ("field: expected ..., found ...", see :func:`ddeval.config.validate_config`)."""
        problems = positive(self, "batch_size", "sequences_split_num") + non_negative(self, "num_workers")
        if len(self.input_size) != 2 or not all(isinstance(v, int) and v > 0 for v in self.input_size):
            problems.append(f"input_size: expected two positive integers (W, H), found {self.input_size!r}")
        for name in ("infos_dir", "train_split", "test_split"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                problems.append(f"{name}: expected a non-empty string, found {getattr(self, name)!r}")
        if self.loader == "features" and not (isinstance(self.features_dir, str) and self.features_dir):
            problems.append(f"features_dir: expected the `ddeval cache-features --out` folder for loader 'features', "
                            f"found {self.features_dir!r}")
        if self.loader != "gt_perception" and not self.perception_noise.clean:
            problems.append(f"perception_noise: expected all zero unless loader is 'gt_perception' (it perturbs the GT "
                            f"perception only), found {self.perception_noise.summary()} with loader {self.loader!r}")
        return problems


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
    # torchrun: DistributedDataParallel looks for parameters without a gradient after each forward (needed when a
    # model skips a branch on some steps; they then get no update, as on one process); False is faster
    find_unused_parameters: bool = False

    def validate(self) -> List[str]:
        """Out-of-range values ("field: expected ..., found ...", see :func:`ddeval.config.validate_config`)."""
        return (positive(self, "iterations", "lr", "checkpoint_interval", "log_interval", "max_nonfinite_steps",
                         "base_batch_size")
                + non_negative(self, "weight_decay", "backbone_lr_mult", "warmup_iters", "seed")
                + in_range(self, "warmup_ratio", 0.0, 1.0, low_open=True)
                + in_range(self, "min_lr_ratio", 0.0, 1.0))  # any grad_clip: <= 0 measures without clipping


@dataclass(frozen=True)
class Experiment:
    """model: a plugin config dataclass with `build() -> ddeval.interfaces.DrivingModel`."""

    model: Any
    name: str = "experiment"
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
