"""The model contract between the engine (ddeval) and the models (plugins): `DrivingModel`, its batches, its results.

A model is built from its config (`config.model.build()`, defined by the plugin), so ddeval never imports plugins.
The engine talks to it only through the calls below (docs/models.md has the same contract with examples):

* **build**: `experiment.model.build()` -> a `DrivingModel`; under torchrun every rank builds it from the same seed
  and rank 0's weights are broadcast.
* **train** (`ddeval train`): `model.train()` once, then per iteration `model(batch)` -- the module's `__call__`,
  through `torch.nn.parallel.DistributedDataParallel` under torchrun, so hooks, DDP and `torch.compile` apply --
  which in training mode is `loss(batch)`: a dict of scalar tensors; the entries whose name contains "loss" are
  summed into the optimised total, the others are logged only. A batch is `data.batch_size / world_size` frames,
  one per sampler slot, the slots' sequences streamed in time order (`new_sequence` marks a slot's first frame).
* **test** (`ddeval test`): `model.eval()` under `torch.inference_mode()`; `model.reset()` at the first frame of
  every scene (temporal state: instance banks, memories); then one `model(batch)` per batch -- in eval mode
  `infer(batch)` -- returning one `Prediction` with a field for each of the model's `tasks`. Batches never cross a
  scene; camera models get one frame per batch, in time order.
* **attributes**: `inputs` (an `InputSpec`, the batch fields it reads, recorded in the predictions file's
  `meta.inputs`), `tasks` (what `infer` fills, recorded as `meta.tasks`), `horizon` / `dt` of the plan, optionally
  `backbone_prefixes` (parameter names that get `train.backbone_lr_mult`) and `anchor_metadata` (stored in
  checkpoints). Temporal state that must survive `--resume` lives in the `state_dict` (`get_extra_state`).

Batch fields: one set of names for both loaders (`data.loader`), listed in `BATCH_FIELDS` (name -> description).
Frames and units (DESIGN.md): current LIDAR_TOP frame, x right, y forward, z up, metres; waypoints 0.5 s apart.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import nn

Array = Union[torch.Tensor, np.ndarray]

#: The batch fields a model may read, by name: shape (B = batch), dtype, meaning and which loader gives them.
#: "infos" = image-free batches from the info records (`ddeval.data.info_batches`); "images" = the camera dataset
#: (`ddeval.data.dataset`, whose docstring lists its further sensor and target fields: img, projection_mat, ...).
#: Both loaders use the same names for the same quantities.
BATCH_FIELDS: Dict[str, str] = {
    "token": "list[str] (B,) sample tokens; both loaders",
    "index": "(B,) int64 index into the time-sorted info records; both loaders",
    "new_sequence": "(B,) bool, first frame of a sequence in its batch slot (temporal state starts again); "
                    "both loaders",
    "ego_status": "(B, 10) float32 CAN bus, vehicle frame: accel (3), rotation rate (3), velocity (3), steering (1); "
                  "both loaders",
    "command": "(B,) int64 driving command 0 right, 1 left, 2 straight (derived from the GT future); both loaders",
    "ego_fut_cmd": "(B, 3) float32 the command one-hot [right, left, straight]; both loaders",
    "ego_fut_trajs": "(B, 6, 2) float32 GT ego future, absolute lidar-origin waypoints at +0.5 .. +3 s (only "
                     "planners that declare gt_future may read it at test time); both loaders",
    "ego_fut_masks": "(B, 6) float32 1 where the GT waypoint exists (0 past the scene end); both loaders",
    "ego_hist_trajs": "(B, 2, 2) float32 lidar-origin positions 1.0 s and 0.5 s ago (oldest first) in the current "
                      "lidar frame, zero before the scene start; loader 'infos'",
    "ego_hist_masks": "(B, 2) float32 1 where the past position exists; loader 'infos'",
}


#: A batch of loader 'features' (`ddeval.data.feature_cache`) has this field set to True: it holds a stage-2 model's
#: cached `planner_inputs` (stage 1's outputs, written by `ddeval cache-features`) instead of camera images, plus
#: `token`, `index` and `new_sequence`; the model then runs only its planner (docs/stage2.md).
CACHED_FEATURES = "cached_features"
#: A batch of loader 'gt_perception' (`ddeval.data.gt_perception`) has this field set to True: its perception is the
#: ground truth (`percept_*` fields: GT boxes, tracking ids and polylines, optionally perturbed) instead of camera
#: images; a stage-2 model then runs only its planner on them (docs/gt_perception.md).
GT_PERCEPTION = "gt_perception"


@dataclass(frozen=True)
class InputSpec:
    """What a model reads. Recorded in the predictions file's `meta.inputs`."""

    camera: bool = False
    ego_status: bool = False
    command: bool = False
    ego_history: bool = False
    gt_future: bool = False  # only oracles; their numbers are floors, not results

    def to_dict(self) -> Dict[str, object]:
        """The predictions file's `meta.inputs` (docs/predictions.md); the command is the one derived from the GT
        future (x at +3 s beyond +-2 m), as in SparseDrive / DiffusionDrive."""
        out: Dict[str, object] = {k: getattr(self, k) for k in self.__dataclass_fields__}
        out["command_source"] = "gt_future" if self.command else "none"
        return out


@dataclass
class PlanOutput:
    """plan (B, T, 2) absolute waypoints; optional candidates (B, M, T, 2) and their scores (B, M)."""

    plan: torch.Tensor
    candidates: Optional[torch.Tensor] = None
    scores: Optional[torch.Tensor] = None
    extras: Dict[str, torch.Tensor] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.plan.dim() != 3 or self.plan.shape[-1] != 2:
            raise ValueError(f"PlanOutput.plan: expected (B, T, 2), received {tuple(self.plan.shape)}")
        bad = self.candidates is not None and (self.candidates.dim() != 4
                                               or self.candidates.shape[0] != self.plan.shape[0])
        if bad:
            raise ValueError(f"PlanOutput.candidates: expected (B, M, T, 2), received {tuple(self.candidates.shape)}")


@dataclass
class Detections:
    """One sample's 3-D boxes in its current LIDAR_TOP frame.

    boxes (n, 9) [x, y, z, l, w, h, yaw, vx, vy]: geometric centre (m), index 3 = the extent along the heading
    (nuScenes l), index 4 = nuScenes w, raw nuScenes yaw (rad), velocity (m/s); scores (n,); names: n nuScenes
    detection names. `ddeval test` converts them to submission boxes in the global frame with the sample's poses
    (`ddeval.metrics.submission.lidar_boxes_to_submission`). Tensors or numpy arrays.
    """

    boxes: Array
    scores: Array
    names: List[str]

    def __post_init__(self) -> None:
        n = len(self.names)
        if tuple(self.boxes.shape) != (n, 9) or tuple(self.scores.shape) != (n,):
            raise ValueError(f"Detections: expected boxes ({n}, 9) and scores ({n},) for {n} names, received "
                             f"{tuple(self.boxes.shape)} and {tuple(self.scores.shape)}")


@dataclass
class MapPolylines:
    """One sample's map elements in its current LIDAR_TOP frame.

    points (m, P, 2) polyline vertices (m); scores (m,); labels: m of "ped_crossing" | "divider" | "boundary".
    Tensors or numpy arrays.
    """

    points: Array
    scores: Array
    labels: List[str]

    def __post_init__(self) -> None:
        m = len(self.labels)
        if self.points.shape[0] != m or self.points.shape[-1] != 2 or tuple(self.scores.shape) != (m,):
            raise ValueError(f"MapPolylines: expected points ({m}, P, 2) and scores ({m},) for {m} labels, received "
                             f"{tuple(self.points.shape)} and {tuple(self.scores.shape)}")


@dataclass
class Prediction:
    """What one inference call (`model(batch)` in eval mode) returns for a batch of B frames.

    plan: the batch's `PlanOutput` (task "planning"); detection: B `Detections` (task "detection"); map: B
    `MapPolylines` (task "map"); extras: anything else a model hands on; of it, ``ddeval test`` writes only
    ``extras["motion"]`` (task "motion": the forecast rows of the boxes it writes, in their order). A field is None
    when the model does not do that task.
    """

    plan: Optional[PlanOutput] = None
    detection: Optional[List[Detections]] = None
    map: Optional[List[MapPolylines]] = None
    extras: Dict[str, Any] = field(default_factory=dict)

    def check(self, tasks: Sequence[str], batch_size: int, where: str) -> None:
        """Raise ValueError unless every task in `tasks` has its field, of `batch_size` samples."""
        sizes = {"planning": None if self.plan is None else self.plan.plan.shape[0],
                 "detection": None if self.detection is None else len(self.detection),
                 "map": None if self.map is None else len(self.map)}
        for task in tasks:
            if task in sizes and sizes[task] != batch_size:
                raise ValueError(f"{where}: task {task!r} needs its Prediction field for each of the {batch_size} "
                                 f"samples, received {'none' if sizes[task] is None else sizes[task]}")


class DrivingModel(nn.Module):
    """Base class of every model ddeval trains or tests (planners, perception-only models, both).

    Subclasses set `inputs` (and `tasks` when they do more or other than planning) and implement:

    * `loss(batch) -> {name: scalar tensor}` if trainable (called by `forward` in training mode);
    * `plan(batch) -> PlanOutput` for a planner; the default `infer` wraps it in a `Prediction`;
    * or `infer(batch) -> Prediction` directly when the model predicts more than a plan (one call per frame for all
      tasks, so that perception runs once);
    * `reset()` if it carries temporal state between frames.

    `forward(batch)` dispatches on the module mode: training -> `loss(batch)`, eval -> `infer(batch)`.
    """

    inputs: InputSpec = InputSpec()
    #: what `infer` predicts, a subset of ddeval.eval.predictions.TASKS ("planning", "detection", "map")
    tasks: Tuple[str, ...] = ("planning",)
    horizon: int = 6
    dt: float = 0.5

    def forward(self, batch: Mapping[str, Any]) -> Union[Dict[str, torch.Tensor], Prediction]:
        """Training mode: `loss(batch)`; eval mode: `infer(batch)`. The engine calls the module itself
        (`model(batch)`), never `forward` directly, so that DDP and hooks see the call."""
        return self.loss(batch) if self.training else self.infer(batch)

    def infer(self, batch: Mapping[str, Any]) -> Prediction:
        """The predictions of one batch (see `Prediction`); default: `Prediction(plan=self.plan(batch))`."""
        return Prediction(plan=self.plan(batch))

    def plan(self, batch: Mapping[str, Any]) -> PlanOutput:
        """The batch's plans (B, T, 2) absolute waypoints (planners implement it)."""
        raise TypeError(f"{type(self).__name__} predicts only {list(self.tasks)}: it has no plan")

    def loss(self, batch: Mapping[str, Any]) -> Dict[str, torch.Tensor]:
        """The training losses of one batch: {name: scalar tensor} (trainable models implement it)."""
        raise TypeError(f"{type(self).__name__} has nothing to train (it has no loss)")

    def reset(self) -> None:
        """Forget temporal state carried between frames (instance banks, memories). `ddeval test` calls it at the
        start of every scene, so results do not depend on which scenes a process ran before. No-op here."""

    @property
    def trainable(self) -> bool:
        """True when the class implements `loss`."""
        return type(self).loss is not DrivingModel.loss
