"""SparseDrive (stage 2): sparse perception + the parallel motion planner, one perception pass per frame.

`SparseDrivePlanner` is a `SparsePerception` (same parameter names, so a stage-1 checkpoint loads into it) with a
`motion_plan_head`. Training mode: `model(batch)` = stage-1 losses + motion / planning losses. Eval mode: one
`Prediction` with the plan (the GT command's row, collision-rescored), its candidates and scores, detection, map,
and in `extras` the motion forecasts of the decoded boxes ({"motion": B {"trajectories", "probabilities"}}, task
"motion": `ddeval test` writes them) and all 3 x K plan candidates. Lidar frame, metres, absolute waypoints 0.5 s apart.
"""
from __future__ import annotations

from typing import Any, Dict, Mapping, Optional, Tuple

import torch
from torch import nn

from ddeval.errors import InputError
from ddeval.interfaces import InputSpec, PlanOutput, Prediction
from ddeval_plugins.sparse_perception.model import PerceptionOutput, SparsePerception

from .decode import decode_motion, decode_planning
from .head import MotionPlanningHead, MotionPlanOutput
from .losses import head_losses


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
    #: what a stage-1 checkpoint lacks (`model.init_from` may leave exactly these keys missing)
    init_new_prefixes = ("motion_plan_head.",)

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
            for m in self.motion_plan_head.modules():
                if isinstance(m, nn.modules.batchnorm._BatchNorm):
                    m.eval()
        return self

    @property
    def tasks(self) -> Tuple[str, ...]:  # type: ignore[override]
        return ("planning", "detection", "map", "motion")

    def reset(self) -> None:
        """Forget the instance banks and the motion queues."""
        super().reset()
        self.motion_plan_head.reset()

    def run(self, batch: Mapping[str, Any]) -> Tuple[PerceptionOutput, MotionPlanOutput]:
        """One perception pass and the motion planner on it."""
        out = self.perceive(batch)
        mp = self.motion_plan_head(out.det, out.map, out.feature_maps, self.metas(batch), self.det_head.anchor_encoder,
                                   self.det_head.instance_bank.mask)
        return out, mp

    def loss(self, batch: Mapping[str, Any]) -> Dict[str, torch.Tensor]:
        """Stage-1 losses + `loss_motion_*` / `loss_plan_*` (motion targets through the det head's last-layer
        Hungarian indices of this call)."""
        out, mp = self.run(batch)
        losses = self.perception_losses(out, batch)
        losses.update(head_losses(mp.motion_classification, mp.motion_prediction, mp.plan_classification,
                                  mp.plan_prediction, mp.plan_status, self.det_head.last_indices, batch))
        return losses

    @torch.no_grad()
    def infer(self, batch: Mapping[str, Any]) -> Prediction:
        """Plan, candidates, scores, detection, map and (extras) motion of one frame per sample."""
        if "command" not in batch:
            raise InputError("SparseDrivePlanner batch", "field 'command' (B,) 0 right, 1 left, 2 straight",
                             "none", "use the images loader, which derives it from the GT future")
        out, mp = self.run(batch)
        decoded = self.decode_perception(out, batch)
        pred = self.perception_prediction(decoded)
        det = out.det
        plan = decode_planning(mp.plan_classification[-1], mp.plan_prediction[-1], batch["command"],
                               mp.motion_classification[-1], mp.motion_prediction[-1], det.prediction[-1],
                               det.classification[-1], self.use_rescore, self.rescore_reference_bug)
        motion = decode_motion(mp.motion_classification[-1], mp.motion_prediction[-1], decoded)
        plan_out = PlanOutput(plan["plan"], plan["candidates"], plan["scores"],
                              {"all_candidates": plan["all_candidates"], "all_scores": plan["all_scores"]})
        return Prediction(plan=plan_out, detection=pred.detection, map=pred.map,
                          extras={"motion": motion, "ego_status": mp.plan_status[-1][:, 0]})

    def num_parameters(self, trainable_only: bool = False) -> Dict[str, int]:
        """Stage-1 counts plus `motion_plan_head`."""
        counts = super().num_parameters(trainable_only)
        counts["motion_plan_head"] = sum(p.numel() for p in self.motion_plan_head.parameters()
                                         if p.requires_grad or not trainable_only)
        counts["total"] += counts["motion_plan_head"]
        return counts
