"""DiffusionDrive (nuScenes): sparse perception + part 1's motion planner with the truncated-diffusion planning head.

`DiffusionDrivePlanner` is a `SparseDrivePlanner` (same stage-1 parameter names; only `motion_plan_head.*` is new
to a stage-1 checkpoint) whose head plans by denoising anchors. Training mode: stage-1 losses + motion, status and
diffusion losses. Eval mode: one `Prediction` per frame: plan = the top mode after part 1's collision rescoring,
candidates / scores = every mode (n_infer), detection, map, and in `extras` the motion forecasts and ego status.
The planning parts take an existing perception pass (`PerceptionOutput`): on a loader-"features" batch it is the
cached one (`planner_inputs` then stores every FPN level of every camera, `feature_levels`, and the cameras'
`projection_mat` / `image_wh`, `cached_metas`, which the trajectory pooler reads).

Start noise: `batch["plan_noise"]` (B, n_infer, T, 2) in normalised units when given (to repeat a run exactly or
feed another implementation the same noise); else drawn from the model's CPU generator, seeded at its first use
after `reset()` from torch's global generator, which `ddeval test` seeds per scene (`scene_seed`). In training the
noise levels likewise: `batch["plan_timesteps"]` (B,) long when given, else drawn. Lidar frame, metres, absolute
waypoints 0.5 s apart.
"""
from __future__ import annotations

from typing import Any, Dict, Mapping, Optional, Tuple

import torch

from ddeval.errors import InputError
from ddeval.profiling import section
from ddeval.interfaces import PlanOutput, Prediction
from ddeval_plugins.motion_planning.decode import decode_planning
from ddeval_plugins.motion_planning.model import SparseDrivePlanner
from ddeval_plugins.sparse_perception.model import PerceptionOutput, SparsePerception

from .head import DiffusionPlanningHead, DiffusionPlanOutput
from .losses import diffusion_head_losses

#: Seeds of the noise generator are drawn below this bound from torch's global generator.
_SEED_BOUND = 2 ** 62
#: The metas a cached batch must give the head: part 1's poses and the cameras the trajectory pooler projects into.
CACHED_METAS = ("T_global", "T_global_inv", "projection_mat", "image_wh")


def pooled_levels(num_levels: int, num_cams: int) -> Tuple[Tuple[int, Tuple[int, ...]], ...]:
    """`feature_levels` of the trajectory pooler: every FPN level (0 .. num_levels - 1) of every camera."""
    return tuple((level, tuple(range(num_cams))) for level in range(num_levels))


class DiffusionDrivePlanner(SparseDrivePlanner):
    """Stage 1's modules plus the DiffusionDrive `motion_plan_head`; reads the GT command at test time (anchors,
    navigation queries and the decoder's row), as the reference.

    Args: as `SparseDrivePlanner`, with a `DiffusionPlanningHead`.
    """

    cached_metas = CACHED_METAS

    def __init__(self, stage1: SparsePerception, motion_plan_head: DiffusionPlanningHead, use_rescore: bool = True,
                 rescore_reference_bug: bool = True, anchor_metadata: Optional[Dict[str, Any]] = None,
                 norm_eval: bool = False):
        super().__init__(stage1, motion_plan_head, use_rescore, rescore_reference_bug, anchor_metadata, norm_eval)
        self._noise_generator: Optional[torch.Generator] = None
        pooler = motion_plan_head.diff_layers[0]  # validated: every cascade layer starts with the pooler
        self.feature_levels = pooled_levels(pooler.num_levels, pooler.num_cams)

    def reset(self) -> None:
        """Forget the banks and queues; the next frame seeds a new noise generator."""
        super().reset()
        self._noise_generator = None

    def noise_generator(self) -> torch.Generator:
        """This scene's CPU generator of start noise (seeded on first use from torch's global generator)."""
        if self._noise_generator is None:
            seed = int(torch.randint(0, _SEED_BOUND, (1,)).item())
            self._noise_generator = torch.Generator().manual_seed(seed)
        return self._noise_generator

    @staticmethod
    def command(batch: Mapping[str, Any]) -> torch.Tensor:
        """batch["command"] (B,), or InputError."""
        if "command" not in batch:
            raise InputError("DiffusionDrivePlanner batch", "field 'command' (B,) 0 right, 1 left, 2 straight",
                             "none", "use the images loader, which derives it from the GT future")
        return batch["command"]

    def plan_head(self, out: PerceptionOutput, batch: Mapping[str, Any], metas: Mapping[str, Any],
                  mask: Optional[torch.Tensor]) -> DiffusionPlanOutput:
        """The planning head on a perception pass of `batch` with its metas and history mask (noise:
        `batch["plan_noise"]` or drawn; training noise levels: `batch["plan_timesteps"]` (B,) or drawn). The GT
        future is read in training only (the "gaussian" prior's x0); at test time it is not an input
        (ddeval.engine.inputs)."""
        noise = batch.get("plan_noise")
        generator = None if self.training or noise is not None else self.noise_generator()
        return self.motion_plan_head(out.det, out.map, out.feature_maps, metas, self.det_head.anchor_encoder, mask,
                                     self.command(batch), noise=noise, generator=generator,
                                     timesteps=batch.get("plan_timesteps"),
                                     gt_trajectory=batch.get("ego_fut_trajs") if self.training else None)

    def run(self, batch: Mapping[str, Any]):  # type: ignore[override]
        """One perception pass (or the cached one of a loader-"features" batch) and the planning head on it."""
        out, metas, mask = self.perception_pass(batch)
        return out, self.plan_head(out, batch, metas, mask)

    def loss(self, batch: Mapping[str, Any]) -> Dict[str, torch.Tensor]:
        """Stage-1 losses + `loss_motion_*`, `loss_plan_status_*` and `loss_diff_{cls,reg}_{k}`; on cached features
        only the planner's (motion targets through the cached Hungarian indices). The targets they were assigned
        stay in `self.last_assignment` (`assignment`; "plan_positive" (B,) and "timesteps" (B,) for the decoder)."""
        out, dp = self.run(batch)
        losses, indices = self.stage1_losses(out, batch)
        head, assigned = diffusion_head_losses(dp, indices, batch)
        losses.update(head)
        self.last_assignment = self.assignment(batch, assigned)
        return losses

    @torch.no_grad()
    def infer(self, batch: Mapping[str, Any]) -> Prediction:
        """Plan, candidates, scores, detection, map and (extras) motion of one frame per sample."""
        out, dp = self.run(batch)
        decoded = self.decode_perception(out, batch)
        pred = self.perception_prediction(decoded)
        return Prediction(plan=self.plan_output(out, dp, batch), detection=pred.detection, map=pred.map,
                          extras=self.frame_extras(dp.motion, decoded))

    def plan_output(self, out: PerceptionOutput, dp: DiffusionPlanOutput, batch: Mapping[str, Any]) -> PlanOutput:
        """Part 1's hierarchical decoder on the N modes: they are tiled into its 3 command rows (as the reference
        tiles its 6), so the command row is all N; collision rescoring (-999), argmax. candidates (B, N, T, 2)
        cumulative, scores (B, N) sigmoid of the rescored logits; extras: noise (B, N, T, 2), anchor_index (N,),
        mode (B,), all_candidates (B, 3, N, T, 2) / all_scores (B, 3, N) (the 3 command rows, as SparseDrive's; only
        the command row is rescored), decoder_calls (B,) long and timestep_labels (B, decoder_calls) long (the label
        of each decoder call of this frame)."""
        with section("decode plan + rescore"):
            det = out.det
            logits = dp.logits[:, None].repeat(1, 1, 3)
            steps = dp.trajectories[:, None].repeat(1, 1, 3, 1, 1)
            plan = decode_planning(logits, steps, self.command(batch), dp.motion.motion_classification[-1],
                                   dp.motion.motion_prediction[-1], det.prediction[-1], det.classification[-1],
                                   self.use_rescore, self.rescore_reference_bug)
            labels = dp.call_labels
            calls = torch.full((labels.shape[0],), labels.shape[1], dtype=torch.long)
        return PlanOutput(plan["plan"], plan["candidates"], plan["scores"],
                          {"noise": dp.noise, "anchor_index": dp.anchor_index, "mode": plan["mode"],
                           "all_candidates": plan["all_candidates"], "all_scores": plan["all_scores"],
                           "decoder_calls": calls, "timestep_labels": labels})
