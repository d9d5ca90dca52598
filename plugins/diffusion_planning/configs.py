"""Config dataclass of DiffusionDrive (nuScenes) stage 2 (SparseDrive's stage-2 settings + the diffusion planner);
`build()` makes a `DiffusionDrivePlanner`. Defaults are the released model (spec/model.md §3): 2 cascade layers,
training noise t < 40, the GT command's 6 anchors, inference from t = 8 with labels [20, 0] ("reference").
`prior="gaussian"` is the vanilla diffusion policy on the same decoder and inputs (docs/diffusiondrive.md)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Dict, List, Optional

from ddeval.config import positive
from ddeval.errors import InputError
from ddeval_plugins.motion_planning.configs import SparseDriveConfig

from .head import ANCHOR_MODES, PRIORS, build_diffusion_head, check_prior
from .model import CACHED_METAS, DiffusionDrivePlanner, pooled_levels
from .schedule import NUM_TRAIN_TIMESTEPS, SCHEDULES, InferenceSchedule, inference_schedule


@dataclass(frozen=True)
class DiffusionDriveConfig(SparseDriveConfig):
    """Diffusion settings on top of `SparseDriveConfig` (whose plan anchors (3, ego_fut_mode, ego_fut_ts, 2) are
    the diffusion anchors; `use_rescore` / `rescore_reference_bug` drive the top-1 choice).

    Training: `t_trunc` (noise levels {0, ..., t_trunc - 1}, 40), `anchors` ("gt_command": the GT command's
    ego_fut_mode anchors, the released code; "all": the 3 x ego_fut_mode of the paper, scored together),
    `num_cascade` decoder layers (2), `map_cross_attention` (the paper's map cross-attention; the code has none).
    Inference (settable with --set at test time; no parameter depends on them): `schedule` ("reference": the
    released code, labels round(arange(steps) t_trunc / steps) reversed, output the last call's raw regression;
    "ddim": labels = the actual noise levels, output the final DDIM sample), `steps` decoder calls, `t_start` noise
    level of the start sample, `n_infer` noisy samples (None: one per anchor; mode i starts from anchor i mod K).
    `prior`: "anchors" (DiffusionDrive) or "gaussian" (the vanilla diffusion policy: training noises K copies of
    the GT at t < t_trunc, set 1000, with an L1 loss on every mode and no classification; inference from pure noise,
    which needs schedule "ddim" with t_start 999: steps=20, n_infer=20 are the paper's roadmap row).
    """

    schedule: str = "reference"
    steps: int = 2
    t_start: int = 8
    t_trunc: int = 40
    n_infer: Optional[int] = None
    anchors: str = "gt_command"
    num_cascade: int = 2
    map_cross_attention: bool = False
    prior: str = "anchors"

    def inference_schedule(self) -> InferenceSchedule:
        """The `InferenceSchedule` of these settings (InputError when they make none)."""
        return inference_schedule(self.schedule, self.steps, self.t_start, self.t_trunc)

    def validate(self) -> List[str]:
        problems = super().validate()
        problems += positive(self, "steps", "t_trunc", "num_cascade")
        if self.schedule not in SCHEDULES:
            problems.append(f"schedule: expected one of {', '.join(SCHEDULES)}, found {self.schedule!r}")
        if self.anchors not in ANCHOR_MODES:
            problems.append(f"anchors: expected one of {', '.join(ANCHOR_MODES)}, found {self.anchors!r}")
        if not (isinstance(self.t_start, int) and 0 <= self.t_start < NUM_TRAIN_TIMESTEPS):
            problems.append(f"t_start: expected an integer in [0, {NUM_TRAIN_TIMESTEPS - 1}], found {self.t_start!r}")
        if isinstance(self.t_trunc, int) and self.t_trunc > NUM_TRAIN_TIMESTEPS:
            problems.append(f"t_trunc: expected at most {NUM_TRAIN_TIMESTEPS}, found {self.t_trunc}")
        if self.n_infer is not None:
            problems += positive(self, "n_infer")
        if self.prior not in PRIORS:
            problems.append(f"prior: expected one of {', '.join(PRIORS)}, found {self.prior!r}")
        if not problems:
            problems += self._schedule_problems()
        return problems

    def _schedule_problems(self) -> List[str]:
        """The InputError of a schedule these settings make none of, or of a prior it does not fit."""
        try:
            schedule = self.inference_schedule()
        except InputError as exc:
            return [f"steps / t_start: {exc}"]
        try:
            check_prior(self.prior, schedule)
        except InputError as exc:
            return [f"prior: {exc}"]
        return []

    def feature_cache_key(self) -> Dict[str, Any]:
        """SparseDrive's key plus what `planner_inputs` stores beyond its: every FPN level of every camera and the
        camera matrices (a SparseDrive cache lacks them, so a DiffusionDrive run refuses it with this difference)."""
        stored = {"feature_levels": [[lv, list(cams)] for lv, cams in pooled_levels(self.num_levels, self.num_cams)],
                  "metas": list(CACHED_METAS)}
        return {**super().feature_cache_key(), "planner_inputs": stored}

    def build(self) -> DiffusionDrivePlanner:  # type: ignore[override]
        stage1 = super(SparseDriveConfig, self).build()  # the perception only: the head is ours
        motion, plan, anchor_meta = self.mode_anchors()
        head = build_diffusion_head(
            motion, plan, self.embed_dims, self.num_groups, self.dropout, self.motion_layers, self.queue_length,
            self.tracking_threshold, self.ego_feature_map_scale, self.num_det, self.num_map, self.num_groups,
            self.num_levels, self.num_cams, self.num_cascade, self.map_cross_attention, self.anchors, self.t_trunc,
            self.inference_schedule(), self.n_infer, self.prior, self.ego_anchor_speed, self.ego_status_embed)
        planner = DiffusionDrivePlanner(stage1, head, self.use_rescore, self.rescore_reference_bug,
                                        {**stage1.anchor_metadata, **anchor_meta}, self.norm_eval)
        return self.finish_build(planner)


def from_sparsedrive(experiment: Any, name: str, **diffusion: Any) -> Any:
    """A SparseDrive stage-2 `Experiment` (model `SparseDriveConfig`) as DiffusionDrive: every SparseDrive model
    field, data and train setting kept, the model a `DiffusionDriveConfig` (with `diffusion` fields), renamed."""
    if not isinstance(experiment.model, SparseDriveConfig):
        raise InputError("from_sparsedrive experiment", "a model SparseDriveConfig", type(experiment.model).__name__)
    kept = {f.name: getattr(experiment.model, f.name) for f in dataclasses.fields(SparseDriveConfig)}
    return dataclasses.replace(experiment, name=name, model=DiffusionDriveConfig(**kept, **diffusion))
