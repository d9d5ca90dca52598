"""SparseDrive (stage 2): sparse perception + the parallel motion planner, one perception pass per frame.

`SparseDrivePlanner` is a `SparsePerception` (same parameter names, so a stage-1 checkpoint loads into it) with a
`motion_plan_head`. Training mode: `model(batch)` = stage-1 losses + motion / planning losses. Eval mode: one
`Prediction` with the plan (the GT command's row, collision-rescored), its candidates and scores, detection, map,
and in `extras` the motion forecasts of the decoded boxes ({"motion": B {"trajectories", "probabilities"}}, task
"motion": `ddeval test` writes them) and all 3 x K plan candidates. Lidar frame, metres, absolute waypoints 0.5 s apart.

Frozen perception (loader "features", docs/stage2.md): `planner_inputs(batch)` runs perception once and returns
what the planner, its losses and the decoding consume (`ddeval cache-features` stores it); a batch of those
(`batch["cached_features"]`) makes `model(batch)` run only `motion_plan_head` on them.

Ground-truth perception (loader "gt_perception", docs/gt_perception.md): after `use_ground_truth_perception()` a
batch of GT boxes / ids / polylines (`batch["gt_perception"]`) becomes the perception output (`gt_perception.py`:
the heads' own states, learnt instance features, zero image features) and only the planner runs on it.
"""
from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional, Tuple

import torch

from ddeval.errors import InputError
from ddeval.interfaces import CACHED_FEATURES, GT_PERCEPTION, InputSpec, PlanOutput, Prediction
from ddeval.profiling import section
from ddeval.vocab import DETECTION_CLASSES, MAP_CLASSES
from ddeval_plugins.sparse_perception.head import HeadOutput
from ddeval_plugins.sparse_perception.model import OPTIONAL_META_KEYS, PerceptionOutput, SparsePerception
from ddeval_plugins.sparse_perception.resnet import freeze_norms

from .decode import decode_motion, decode_planning, raw_motion_outputs
from .gt_perception import IMAGE_FEATURES, GTPerception, centre_projection, gt_det_indices, zero_feature_maps
from .head import MotionPlanningHead, MotionPlanOutput
from .losses import head_losses

#: The batch fields the planner's losses read, stored next to the features by `planner_inputs`.
TARGET_FIELDS = ("agent_fut_offsets", "agent_fut_masks", "ego_fut_trajs", "ego_fut_masks", "command", "ego_status")
#: `HeadOutput` fields of the last decoder layer in `planner_inputs` (`det_*`, `map_*`; None ones are left out).
HEAD_FIELDS = ("classification", "prediction", "quality", "instance_feature", "anchor_embed", "instance_id")


def head_fields(prefix: str, out: HeadOutput) -> Dict[str, torch.Tensor]:
    """`{prefix}_{field}`: the last layer's logits (B, A, C), anchors (B, A, S), quality (B, A, 2), features and
    anchor embeds (B, A, D) and ids (B, A) of a head (the fields that are not None)."""
    values = {"classification": out.classification[-1], "prediction": out.prediction[-1],
              "quality": out.quality[-1], "instance_feature": out.instance_feature,
              "anchor_embed": out.anchor_embed, "instance_id": out.instance_id}
    return {f"{prefix}_{k}": v for k, v in values.items() if v is not None}


def cached_head(prefix: str, batch: Mapping[str, Any]) -> HeadOutput:
    """The `HeadOutput` (last layer only) of `head_fields` read back from a batch."""
    get = {k: batch.get(f"{prefix}_{k}") for k in HEAD_FIELDS}
    return HeadOutput(classification=[get["classification"]], prediction=[get["prediction"]],
                      quality=[get["quality"]], instance_feature=get["instance_feature"],
                      anchor_embed=get["anchor_embed"], instance_id=get["instance_id"])


class SparseDrivePlanner(SparsePerception):
    """Stage 1's modules plus `motion_plan_head`; reads the GT command (an input at test time, as the reference).

    Args:
        stage1: the `SparsePerception` parts (its modules are taken over). motion_plan_head: `MotionPlanningHead`.
        use_rescore: collision-aware rescoring in the planning decoder (True).
        rescore_reference_bug: reproduce the reference's row-indexed ego-box shift (True; False shifts the ego box
            0.5 m forward as intended).
        norm_eval: keep the motion head's BatchNorms (ego feature encoder) in eval mode while training, as the
            backbone's with `norm_eval` (then W processes train as one; SparseDrive: False).
    """

    inputs = InputSpec(camera=True, command=True)
    #: what a stage-1 checkpoint lacks (`model.init_from` may leave exactly these keys missing); also the only
    #: parameters that train on cached features (`freeze_perception`)
    init_new_prefixes = ("motion_plan_head.",)
    #: the FPN maps the planner reads, as (level, cameras): the stride-32 level (-1 = the last) of CAM_FRONT;
    #: `planner_inputs` stores exactly these (a planner that pools more levels or cameras lists them)
    feature_levels: Tuple[Tuple[int, Tuple[int, ...]], ...] = ((-1, (0,)),)
    #: the metas the planner reads besides the ego status (a `TARGET_FIELDS` one): `planner_inputs` stores them and
    #: a cached batch passes them to the head (a planner that projects into the cameras adds its matrices)
    cached_metas: Tuple[str, ...] = ("T_global", "T_global_inv")
    #: put the motion head's raw per-slot outputs in `Prediction.extras["raw"]` (`raw_motion_outputs`; config
    #: `model.raw_outputs`, off by default: they are A x M x 12 x 2 numbers per frame)
    raw_outputs: bool = False
    #: the target assignment of the last `loss` call (`assignment`): None before the first
    last_assignment: Optional[Dict[str, Any]] = None
    #: the parameters that train on the ground-truth-perception track (`use_ground_truth_perception`): the planner,
    #: the GT instance encoders and the two heads' anchor encoders (which embed the GT states)
    gt_track_prefixes = ("motion_plan_head.", "gt_perception.", "det_head.anchor_encoder.", "map_head.anchor_encoder.")
    #: what the image features are on the GT track (meta.inputs.image_features)
    gt_image_features = IMAGE_FEATURES

    def __init__(self, stage1: SparsePerception, motion_plan_head: MotionPlanningHead, use_rescore: bool = True,
                 rescore_reference_bug: bool = True, anchor_metadata: Optional[Dict[str, Any]] = None,
                 norm_eval: bool = False):
        if stage1.map_head is None:
            raise InputError("SparseDrivePlanner", "a perception model with a map head", "none")
        super().__init__(stage1.backbone, stage1.neck, stage1.det_head, stage1.map_head, stage1.depth_net,
                         stage1.grid_mask, anchor_metadata or stage1.anchor_metadata)
        self.motion_plan_head = motion_plan_head
        self.det_head.ids_in_training = True
        self.use_rescore, self.rescore_reference_bug, self.norm_eval = use_rescore, rescore_reference_bug, norm_eval

    def train(self, mode: bool = True) -> "SparseDrivePlanner":
        """nn.Module.train, with the motion head's BatchNorms kept in eval mode under `norm_eval`."""
        super().train(mode)
        if mode and self.norm_eval:
            freeze_norms(self.motion_plan_head)
        return self

    @property
    def tasks(self) -> Tuple[str, ...]:  # type: ignore[override]
        """Planning, detection, map and motion; on the GT track planning only (its detection and map would be the
        GT it was given, and the motion rows follow the detection rows)."""
        if getattr(self, "gt_perception", None) is not None:
            return ("planning",)
        return ("planning", "detection", "map", "motion")

    def reset(self) -> None:
        """Forget the instance banks and the motion queues."""
        super().reset()
        self.motion_plan_head.reset()

    def perception_pass(self, batch: Mapping[str, Any]) -> Tuple[PerceptionOutput, Dict[str, Any],
                                                                  Optional[torch.Tensor]]:
        """The perception output of a frame (a live pass, the cached one of a loader-"features" batch or the GT one
        of a loader-"gt_perception" batch), the metas the head reads and the detection bank's history mask (B,)
        (None without history)."""
        if batch.get(GT_PERCEPTION):
            return self.gt_perception_pass(batch)
        if batch.get(CACHED_FEATURES):
            out, mask = self.cached_perception(batch)
            return out, {k: batch[k] for k in self.cached_metas + OPTIONAL_META_KEYS if k in batch}, mask
        out = self.perceive(batch)
        return out, self.metas(batch), self.det_head.instance_bank.mask

    def run(self, batch: Mapping[str, Any]) -> Tuple[PerceptionOutput, MotionPlanOutput]:
        """One perception pass (or the cached one of a loader-"features" batch) and the motion planner on it."""
        out, metas, mask = self.perception_pass(batch)
        mp = self.motion_plan_head(out.det, out.map, out.feature_maps, metas, self.det_head.anchor_encoder, mask)
        return out, mp

    def stage1_losses(self, out: PerceptionOutput, batch: Mapping[str, Any]) -> Tuple[Dict[str, torch.Tensor], List]:
        """The perception losses of a live pass and the det head's last-layer Hungarian (pred, GT) indices (the
        motion targets); on cached features no losses (perception is frozen) and the cached indices."""
        if batch.get(GT_PERCEPTION) or batch.get(CACHED_FEATURES):
            return {}, self.fixed_det_indices(batch)
        return self.perception_losses(out, batch), self.det_head.last_indices

    def fixed_det_indices(self, batch: Mapping[str, Any]) -> List[Tuple[torch.Tensor, torch.Tensor]]:
        """The motion targets' (slot, GT) pairs when perception does not train: the cached Hungarian match of a
        loader-"features" batch, or the GT boxes' own slots on the GT track."""
        if batch.get(GT_PERCEPTION):
            return gt_det_indices(batch["percept_gt_index"], self.det_head.instance_bank.num_anchor)
        return [(idx[0], idx[1]) for idx in batch["det_indices"]]

    def loss(self, batch: Mapping[str, Any]) -> Dict[str, torch.Tensor]:
        """Stage-1 losses + `loss_motion_*` / `loss_plan_*` (motion targets through the det head's last-layer
        Hungarian indices of this call); on cached features only the planner's losses (indices from the cache).
        The targets they were assigned stay in `self.last_assignment` (`assignment`)."""
        out, mp = self.run(batch)
        losses, indices = self.stage1_losses(out, batch)
        head, modes = head_losses(mp.motion_classification, mp.motion_prediction, mp.plan_classification,
                                  mp.plan_prediction, mp.plan_status, indices, batch)
        losses.update(head)
        self.last_assignment = self.assignment(batch, modes)
        return losses

    def assignment(self, batch: Mapping[str, Any], planner: Mapping[str, Any]) -> Dict[str, Any]:
        """The target assignment of a `loss` call on `batch`: "det_indices" / "map_indices" (per decoder layer, per
        sample (pred_idx, gt_idx) or None: the Hungarian matches), "map_permutation" (per layer, per sample (n,)
        the GT ordering each matched polyline's target takes, or None), plus the `planner` entries (its losses'
        positive modes: "motion_mode" per refine (B, A), -1 for no target, and "plan_mode" (B,) / DiffusionDrive's
        "plan_positive"). On cached features the det matches are the cached last-layer ones (one entry) and there
        are no map matches (None): perception is frozen and has no losses. On GT perception the det matches are the
        GT boxes' own slots (`gt_det_indices`)."""
        if batch.get(GT_PERCEPTION) or batch.get(CACHED_FEATURES):
            det = [self.fixed_det_indices(batch)]
            return {"det_indices": det, "map_indices": None, "map_permutation": None, **planner}
        return {"det_indices": list(self.det_head.layer_indices), "map_indices": list(self.map_head.layer_indices),
                "map_permutation": list(self.map_head.layer_permutations), **planner}

    def frame_extras(self, mp: MotionPlanOutput, decoded: List[Dict[str, Any]]) -> Dict[str, Any]:
        """`Prediction.extras` of a frame: "motion" (the decoded boxes' forecasts, `decode_motion`), "ego_status"
        (B, 10) and, with `raw_outputs`, "raw" (`raw_motion_outputs`: every slot's motion logits and per-step
        displacements, the periods, the queued boxes and their key mask)."""
        with section("decode motion"):
            cls, reg = mp.motion_classification[-1], mp.motion_prediction[-1]
            extras: Dict[str, Any] = {"motion": decode_motion(cls, reg, decoded),
                                      "ego_status": mp.plan_status[-1][:, 0]}
            if self.raw_outputs:
                q = mp.queue
                extras["raw"] = raw_motion_outputs(cls, reg, mp.period, mp.ego_period, q.temp_anchor, q.temp_mask)
        return extras

    # -- frozen perception: cached planner inputs ----------------------------------------------------------------
    @torch.no_grad()
    def planner_inputs(self, batch: Mapping[str, Any]) -> Dict[str, Any]:
        """One perception pass (eval mode, frames in scene order after `reset()`) -> what the planner consumes.

        Returns (B leading; lists hold B variable-size tensors): `det_*` / `map_*` (`head_fields`: last-layer
        logits, anchors, quality, instance features, anchor embeds, ids), `feature_map_<level>` (B, n_cam, D, h, w)
        of `feature_levels`, the `cached_metas` (`T_global` / `T_global_inv` (B, 4, 4) float64; DiffusionDrive adds
        `projection_mat` (B, n_cam, 4, 4), `image_wh` (B, n_cam, 2)), `timestamp` (B,) float64 s, the
        `TARGET_FIELDS` the batch has and, with GT boxes, `det_indices`: B (2, n) int64 [prediction, GT] rows of the
        det head's last-layer Hungarian match (the motion targets; fixed, since perception is frozen).
        """
        out = self.perceive(batch)
        fields: Dict[str, Any] = {**head_fields("det", out.det), **head_fields("map", out.map)}
        n = len(out.feature_maps)
        for level, cams in self.feature_levels:
            fields[f"feature_map_{level % n}"] = out.feature_maps[level % n][:, list(cams)]
        fields.update({k: batch[k] for k in self.cached_metas})
        fields["timestamp"] = torch.as_tensor(batch["timestamp"], dtype=torch.float64)
        if "gt_bboxes_3d" in batch:
            self.det_head.loss(out.det, batch["gt_labels_3d"], batch["gt_bboxes_3d"])
            fields["det_indices"] = [_index_pair(idx, out.det.instance_feature.device)
                                     for idx in self.det_head.last_indices]
        fields.update({k: batch[k] for k in TARGET_FIELDS if k in batch})
        return fields

    def cached_perception(self, batch: Mapping[str, Any]) -> Tuple[PerceptionOutput, Optional[torch.Tensor]]:
        """The `PerceptionOutput` of a cached batch (maps back in float32, levels in order) and the history mask
        the detection bank would give this frame (`stream_mask`); where it says the history breaks, the agent queue
        forgets its tracks (previous ids -1), as the fresh instance ids of a live pass make it do."""
        levels = sorted((int(k.rsplit("_", 1)[1]), k) for k in batch if k.startswith("feature_map_"))
        maps = [batch[k].float() for _, k in levels]
        return PerceptionOutput(maps, cached_head("det", batch), cached_head("map", batch)), \
            self.history_mask(batch["timestamp"])

    def history_mask(self, timestamp: torch.Tensor) -> Optional[torch.Tensor]:
        """`stream_mask` of a frame that does not run the detection bank; where it says the history breaks, the
        agent queue forgets its tracks (previous ids -1), as the fresh instance ids of a live pass make it do."""
        mask = self.stream_mask(timestamp)
        queue = self.motion_plan_head.instance_queue
        prev = queue.prev_instance_id
        if prev is not None and mask is not None and prev.shape[0] == mask.shape[0]:
            queue.prev_instance_id = torch.where(mask[:, None].to(prev.device), prev, prev.new_tensor(-1))
        return mask

    # -- the ground-truth-perception track -----------------------------------------------------------------------
    def use_ground_truth_perception(self) -> List[str]:
        """Switch to the GT track (loader "gt_perception"): add `gt_perception` (the learnt GT instance encoders,
        in the heads' D) and train only `gt_track_prefixes`; returns the names of the parameters that train."""
        if getattr(self, "gt_perception", None) is None:
            map_points = self.map_head.instance_bank.anchor.shape[-1] // 2
            self.gt_perception = GTPerception(len(DETECTION_CLASSES), len(MAP_CLASSES), map_points,
                                              self.det_head.embed_dims).to(self.det_head.instance_bank.anchor.device)
        return self.train_only(self.gt_track_prefixes)

    def gt_perception_pass(self, batch: Mapping[str, Any]) -> Tuple[PerceptionOutput, Dict[str, Any],
                                                                    Optional[torch.Tensor]]:
        """`perception_pass` of a loader-"gt_perception" batch: the GT `HeadOutput`s, zero image features (the
        levels and cameras of `feature_levels`) and the metas the head reads (camera matrices that project to the
        image centre where the planner reads `projection_mat`)."""
        if getattr(self, "gt_perception", None) is None:
            raise InputError(f"{type(self).__name__} batch", "a model switched to the GT track "
                             "(use_ground_truth_perception)", "a loader-'gt_perception' batch",
                             "train and test with data.loader=gt_perception (ddeval train / test do the switch)")
        det, mp = self.gt_perception.heads(batch, self.det_head, self.map_head)
        b, device = len(batch["percept_boxes"]), det.prediction[-1].device
        levels, cams = read_levels(self.feature_levels)
        hw = self.motion_plan_head.instance_queue.feature_map_scale
        maps = zero_feature_maps(b, levels, cams, self.det_head.embed_dims, hw, device)
        metas = {k: batch[k] for k in ("T_global", "T_global_inv") + OPTIONAL_META_KEYS if k in batch}
        if "projection_mat" in self.cached_metas:
            metas["projection_mat"], metas["image_wh"] = centre_projection(b, cams, (32.0 * hw[1], 32.0 * hw[0]),
                                                                           device)
        return PerceptionOutput(maps, det, mp), metas, self.history_mask(batch["timestamp"])

    def stream_mask(self, timestamp: torch.Tensor) -> Optional[torch.Tensor]:
        """(B,) bool "history usable" (|dt| <= the bank's max interval to this slot's previous frame) or None (no
        previous frame, or another batch size), by the detection bank's rule; its previous timestamps are kept in
        the bank (so they are in the state dict), which the cached path does not run otherwise."""
        bank = self.det_head.instance_bank
        t, prev = timestamp.double(), bank.cached_timestamp
        mask = None
        if prev is not None and prev.shape == t.shape:
            mask = (t - prev.to(t.device)).abs() <= bank.max_time_interval
        if bank.num_temp_instances > 0:  # the live bank keeps a history only then
            bank.cached_timestamp = t
        bank.mask = mask
        return mask

    def freeze_perception(self) -> List[str]:
        """Turn off the gradients of every parameter outside `init_new_prefixes` (planner-only training on cached
        features); returns the names of the parameters that still train."""
        return self.train_only(self.init_new_prefixes)

    def train_only(self, prefixes: Tuple[str, ...]) -> List[str]:
        """Turn off the gradients of every parameter whose name starts with none of `prefixes`; returns the names
        of the parameters that still train."""
        names = []
        for name, p in self.named_parameters():
            if not name.startswith(prefixes):
                p.requires_grad_(False)
            elif p.requires_grad:
                names.append(name)
        return names

    @torch.no_grad()
    def infer(self, batch: Mapping[str, Any]) -> Prediction:
        """Plan, candidates, scores, detection, map and (extras) motion of one frame per sample."""
        if "command" not in batch:
            raise InputError("SparseDrivePlanner batch", "field 'command' (B,) 0 right, 1 left, 2 straight",
                             "none", "use the images loader, which derives it from the GT future")
        out, mp = self.run(batch)
        decoded = self.decode_perception(out, batch)
        pred = self.perception_prediction(decoded)
        with section("decode plan + rescore"):
            det = out.det
            plan = decode_planning(mp.plan_classification[-1], mp.plan_prediction[-1], batch["command"],
                                   mp.motion_classification[-1], mp.motion_prediction[-1], det.prediction[-1],
                                   det.classification[-1], self.use_rescore, self.rescore_reference_bug)
            plan_out = PlanOutput(plan["plan"], plan["candidates"], plan["scores"],
                                  {"all_candidates": plan["all_candidates"], "all_scores": plan["all_scores"]})
        return Prediction(plan=plan_out, detection=pred.detection, map=pred.map,
                          extras=self.frame_extras(mp, decoded))

    def num_parameters(self, trainable_only: bool = False) -> Dict[str, int]:
        """Stage-1 counts plus `motion_plan_head`."""
        counts = super().num_parameters(trainable_only)
        counts["motion_plan_head"] = sum(p.numel() for p in self.motion_plan_head.parameters()
                                         if p.requires_grad or not trainable_only)
        counts["total"] += counts["motion_plan_head"]
        return counts


def read_levels(feature_levels: Tuple[Tuple[int, Tuple[int, ...]], ...]) -> Tuple[int, int]:
    """(FPN levels, cameras) a planner's `feature_levels` need: every level up to the highest one named (just one
    when it names only the last, -1) and every camera up to the highest."""
    named = [level for level, _ in feature_levels]
    levels = max(named) + 1 if min(named) >= 0 else 1
    return levels, max(max(cams) for _, cams in feature_levels) + 1


def _index_pair(idx: Optional[Tuple[torch.Tensor, torch.Tensor]], device: torch.device) -> torch.Tensor:
    """A Hungarian (pred_idx, gt_idx) pair (or None: no GT) as one (2, n) int64 tensor."""
    if idx is None:
        return torch.zeros(2, 0, dtype=torch.int64, device=device)
    return torch.stack([torch.as_tensor(idx[0]).long(), torch.as_tensor(idx[1]).long().to(device)])
