"""Config dataclass of SparseDrive stage 2 (stage-1 settings + the motion planner); `build()` makes a
`SparseDrivePlanner`. Defaults are SparseDrive-S stage 2 (spec/model.md §2): 33 temporal map instances, 3
interaction layers, queue 4, 6 agent modes x 12 steps, 3 commands x 6 ego modes x 6 steps."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from ddeval.config import in_range, positive
from ddeval_plugins.sparse_perception.configs import SparsePerceptionConfig

from .head import build_motion_plan_head
from .instance_queue import EGO_ANCHOR_SPEEDS
from .mode_queries import (expected_motion_shape, expected_plan_shape, init_motion_anchors, init_plan_anchors,
                           load_mode_anchors)
from .model import SparseDrivePlanner

#: Stage-1 fields that do not change what `planner_inputs` gives in eval mode for given weights (training-only
#: switches, anchor files whose anchors are in the weights): a feature cache stays valid when they change.
NOT_IN_FEATURE_KEY = ("pretrained", "with_cp", "frozen_stages", "norm_eval", "dropout", "attn_drop", "det_anchors",
                      "map_anchors", "depth_loss_weight", "grid_mask_prob", "anchor_seed")


@dataclass(frozen=True)
class SparseDriveConfig(SparsePerceptionConfig):
    """Stage-2 settings on top of `SparsePerceptionConfig`.

    `motion_anchors` / `plan_anchors`: `ddeval kmeans --kind motion / plan` files of shape (num_det_classes,
    fut_mode, fut_ts, 2) / (3, ego_fut_mode, ego_fut_ts, 2) (None: generated arcs, for tiny runs).
    `motion_layers` interaction layers, `queue_length`, `tracking_threshold`, `num_det` / `num_map` attended
    instances, `ego_feature_map_scale` (h, w) of the stride-32 map (input H / 32, W / 32), `use_rescore`,
    `rescore_reference_bug` (reproduce the reference's ego-box shift bug). `ego_anchor_speed`: "predicted" (the
    reference: the ego anchor's VY is the previous frame's predicted speed) or "can_bus" (this frame's CAN-bus speed:
    the planner then reads the ego status, `inputs.ego_status`, like the field's "w/ ego status" rows).
    `ego_status_embed`: add an embedding of this frame's 10-d CAN-bus ego status to the ego query (VAD's and
    BEV-Planner's "w/ ego status" input; not the reference, which never reads it; declares `inputs.ego_status`).
    `raw_outputs`: put the motion head's raw per-slot outputs (motion logits and per-step displacements of every
    detection slot, periods, the decoded queued boxes and key mask) in `Prediction.extras["raw"]` (off by default;
    `ddeval test` does not write them; no parameter depends on it, so `--set model.raw_outputs=True` at test time).
    `init_from`: the stage-1 checkpoint (file, or work dir: its latest) whose weights `ddeval train` loads before
    the first iteration (only `motion_plan_head.*` may be missing; not applied on `--resume`). Unset (None),
    `ddeval train` refuses to start; `"none"` trains from scratch on purpose. `ddeval test` ignores it.
    """

    num_map_temp_instances: int = 33
    motion_anchors: Optional[str] = None
    plan_anchors: Optional[str] = None
    fut_mode: int = 6
    fut_ts: int = 12
    ego_fut_mode: int = 6
    ego_fut_ts: int = 6
    motion_layers: int = 3
    queue_length: int = 4
    tracking_threshold: float = 0.2
    num_det: int = 50
    num_map: int = 10
    ego_feature_map_scale: Tuple[int, int] = (8, 22)
    use_rescore: bool = True
    rescore_reference_bug: bool = True
    ego_anchor_speed: str = "predicted"
    ego_status_embed: bool = False
    raw_outputs: bool = False
    init_from: Optional[str] = None

    def validate(self) -> List[str]:
        problems = super().validate()
        problems += positive(self, "fut_mode", "fut_ts", "ego_fut_mode", "ego_fut_ts", "motion_layers",
                             "queue_length", "num_det", "num_map")
        problems += in_range(self, "tracking_threshold", 0.0, 1.0)
        if self.ego_anchor_speed not in EGO_ANCHOR_SPEEDS:
            problems.append(f"ego_anchor_speed: expected one of {list(EGO_ANCHOR_SPEEDS)}, found "
                            f"{self.ego_anchor_speed!r}")
        for name, cap in (("num_det", "num_det_anchors"), ("num_map", "num_map_anchors")):
            if getattr(self, name) > getattr(self, cap):
                problems.append(f"{name}: expected at most {cap} ({getattr(self, cap)}), found {getattr(self, name)}")
        return problems

    def feature_cache_key(self) -> Dict[str, Any]:
        """The perception settings that decide a feature cache's values (`ddeval cache-features` records them; a
        loader-"features" run with other values is refused): the stage-1 fields but `NOT_IN_FEATURE_KEY`, with this
        config's `num_map_temp_instances`."""
        return {f.name: getattr(self, f.name) for f in fields(SparsePerceptionConfig)
                if f.name not in NOT_IN_FEATURE_KEY}

    def mode_anchors(self) -> Tuple[np.ndarray, np.ndarray, Dict[str, Any]]:
        """The motion (num_det_classes, fut_mode, fut_ts, 2) and plan (3, ego_fut_mode, ego_fut_ts, 2) anchors
        (cumulative metres, lidar frame; loaded and shape-checked, or generated when the field is None) and their
        metadata {"motion", "plan"}; shared by every planner built on this config."""
        c, k, t = self.num_det_classes, self.fut_mode, self.fut_ts
        motion, motion_meta = load_mode_anchors(self.motion_anchors, "motion", expected_motion_shape(c, k, t),
                                                lambda: init_motion_anchors(c, k, t))
        plan, plan_meta = load_mode_anchors(self.plan_anchors, "plan",
                                            expected_plan_shape(self.ego_fut_mode, self.ego_fut_ts),
                                            lambda: init_plan_anchors(self.ego_fut_mode, self.ego_fut_ts))
        return motion, plan, {"motion": motion_meta, "plan": plan_meta}

    def declare_inputs(self, planner: SparseDrivePlanner) -> SparseDrivePlanner:
        """The planner with the ego status declared as an input when its queue reads the CAN bus
        (`InstanceQueue.reads_ego_status`: the ego anchor's speed or the ego-query embedding)."""
        if planner.motion_plan_head.instance_queue.reads_ego_status:
            planner.inputs = dataclasses.replace(planner.inputs, ego_status=True)
        return planner

    def finish_build(self, planner: SparseDrivePlanner) -> SparseDrivePlanner:
        """The settings every planner built on this config takes after construction: the declared inputs
        (`declare_inputs`) and `raw_outputs`."""
        planner.raw_outputs = self.raw_outputs
        return self.declare_inputs(planner)

    def build(self) -> SparseDrivePlanner:  # type: ignore[override]
        stage1 = super().build()
        motion, plan, anchor_meta = self.mode_anchors()
        head = build_motion_plan_head(motion, plan, self.embed_dims, self.num_groups, self.dropout, self.motion_layers,
                                      self.queue_length, self.tracking_threshold, self.ego_feature_map_scale,
                                      self.num_det, self.num_map, ego_anchor_speed=self.ego_anchor_speed,
                                      ego_status_embed=self.ego_status_embed)
        meta = {**stage1.anchor_metadata, **anchor_meta}
        planner = SparseDrivePlanner(stage1, head, self.use_rescore, self.rescore_reference_bug, meta, self.norm_eval)
        return self.finish_build(planner)


#: The ground-truth-perception track's training recipe (docs/gt_perception.md): planner-only, from scratch, batch 8.
GT_TRACK_TRAIN = dict(iterations=1500, lr=1e-3, base_batch_size=8, warmup_iters=50, checkpoint_interval=250,
                      log_interval=50)


def on_gt_track(experiment: Any, name: str, ego_status: bool = False, batch_size: int = 8) -> Any:
    """A stage-2 `Experiment` moved to the ground-truth-perception track (`data.loader="gt_perception"`,
    `model.init_from="none"`: no stage-1 run is read) with `GT_TRACK_TRAIN`; `ego_status` adds the CAN-bus input
    (`ego_status_embed` and the ego anchor's speed from the CAN bus, the "w/ ego status" rows)."""
    model = dataclasses.replace(experiment.model, init_from="none")
    if ego_status:
        model = dataclasses.replace(model, ego_status_embed=True, ego_anchor_speed="can_bus")
    return dataclasses.replace(experiment, name=name, model=model,
                               data=dataclasses.replace(experiment.data, loader="gt_perception",
                                                        batch_size=batch_size),
                               train=dataclasses.replace(experiment.train, **GT_TRACK_TRAIN))
