"""DiffusionDrive's planning head: part 1's motion planner (queue, ego query, interaction layers, motion branch,
ego status) followed by the truncated-diffusion planner (spec/model.md §3): anchors + noise -> the cascade decoder
-> per-mode trajectories and confidences.

Frames: the current keyframe's LIDAR_TOP frame (x right, y forward), metres, 0.5 s per step; trajectories are
per-step displacements (T, 2) unless a name says cumulative. Module names follow the reference checkpoint
(`head.motion_plan_head.*` in `shared/reference/checkpoints/diffusiondrive_small_stage2.json`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from ddeval.errors import InputError
from ddeval.profiling import section
from ddeval_plugins.motion_planning.head import MotionPlanningHead, MotionPlanOutput
from ddeval_plugins.motion_planning.instance_queue import InstanceQueue
from ddeval_plugins.motion_planning.layers import motion_operation_order
from ddeval_plugins.motion_planning.losses import absolute_to_steps, select_command
from ddeval_plugins.motion_planning.mode_queries import NUM_COMMANDS, sine_embedding
from ddeval_plugins.sparse_perception.deformable import at_least_fp32
from ddeval_plugins.sparse_perception.head import HeadOutput

from .decoder import (WAYPOINT_EMBED_DIMS, DiffusionLayers, diffusion_layer_builders, diffusion_operation_order,
                      plan_pos_encoder, time_mlp)
from .interaction import MotionStatusRefinement, build_interact_layers
from .normalize import TrajectoryNormalizer
from .schedule import (NUM_TRAIN_TIMESTEPS, InferenceSchedule, TruncatedDiffusion, inference_schedule,
                       training_timesteps)

ANCHOR_MODES = ("gt_command", "all")
#: Where a diffusion starts: "anchors" (DiffusionDrive: the anchors noised to a truncated level) or "gaussian" (the
#: vanilla diffusion policy: training noises the GT over the whole schedule, inference starts from pure noise).
PRIORS = ("anchors", "gaussian")


def check_prior(prior: str, schedule: InferenceSchedule) -> None:
    """InputError unless `prior` is one of PRIORS and, for "gaussian", the schedule is a genuine DDIM from the top
    noise level (pure noise is the sample at t = 999; the labels must be the actual noise levels)."""
    if prior not in PRIORS:
        raise InputError("diffusion prior", f"one of {', '.join(PRIORS)}", repr(prior))
    top = NUM_TRAIN_TIMESTEPS - 1
    if prior == "gaussian" and (schedule.raw_output or schedule.start_t != top):
        raise InputError("diffusion prior 'gaussian' (pure-noise start)", f"schedule 'ddim' with t_start {top}",
                         f"schedule {schedule.name!r} with t_start {schedule.start_t}",
                         f"set schedule='ddim', t_start={top} (e.g. steps=20 for labels 999, 949, ..., 49)")


def checked_timesteps(timesteps: torch.Tensor, batch_size: int) -> torch.Tensor:
    """Given training noise levels (`batch["plan_timesteps"]`) as (B,) long, or InputError: integers in
    [0, NUM_TRAIN_TIMESTEPS - 1], one per sample."""
    t = torch.as_tensor(timesteps)
    where = "diffusion training timesteps (batch['plan_timesteps'])"
    if tuple(t.shape) != (batch_size,) or t.is_floating_point() or t.is_complex() or t.dtype == torch.bool:
        raise InputError(where, f"an integer tensor of shape ({batch_size},), one noise level per sample",
                         f"{t.dtype} of shape {tuple(t.shape)}", "pass torch.long levels, e.g. the reference's draws")
    if t.numel() and (int(t.min()) < 0 or int(t.max()) >= NUM_TRAIN_TIMESTEPS):
        raise InputError(where, f"levels in [0, {NUM_TRAIN_TIMESTEPS - 1}]", f"[{int(t.min())}, {int(t.max())}]")
    return t.long()


@dataclass
class DecoderContext:
    """What every decoder call of one frame attends to (B samples, S = num_det + 1 keys, K anchors).

    feat_sel / embed_sel (B, S, D): the top detections and the frame's initial ego query, with their anchor embeds.
    ego_embed (B, 1, D): the ego anchor embed. navigation (B, K, D): the navigation queries of the anchors used.
    map_feature / map_embed (B, M, D): the top map elements (used only with map cross-attention).
    feature_maps: FPN levels (B, N_cam, D, h, w). projection_mat (B, N_cam, 4, 4), image_wh (B, N_cam, 2).
    agent_mask / map_mask: (B, S) / (B, M) key padding masks of part 1 (True = padding; the GT track), or None.
    """

    feat_sel: torch.Tensor
    embed_sel: torch.Tensor
    ego_embed: torch.Tensor
    navigation: torch.Tensor
    map_feature: torch.Tensor
    map_embed: torch.Tensor
    feature_maps: Sequence[torch.Tensor]
    projection_mat: torch.Tensor
    image_wh: torch.Tensor
    agent_mask: Optional[torch.Tensor] = None
    map_mask: Optional[torch.Tensor] = None


@dataclass
class DiffusionPlanOutput:
    """`DiffusionPlanningHead.forward` for one frame of B samples, N modes (K anchors in training, `n_infer` at
    inference), T steps.

    Attributes:
        motion: part 1's output (motion, ego status; its plan lists hold None).
        anchors: (B, K, T, 2) per-step displacements of the anchors diffused (plan_anchor[command] or all 18);
            with the "gaussian" prior the anchors of the same selection, used only for their count K.
        plan_classification / plan_prediction: per cascade layer of the last decoder call, (B, N) logits and
            (B, N, T, 2) per-step displacements (m).
        trajectories, logits: the output, (B, N, T, 2) per-step displacements and (B, N) logits (training: the last
            layer's; "reference": the last call's raw regression; "ddim": the final DDIM sample). With the
            "gaussian" prior (no classification loss) the logits are zeros: no mode is preferred.
        timesteps: (B,) the training noise levels (None at inference). labels: the timestep labels of the calls.
        call_labels: (B, n_calls) long, the timestep label each decoder call of this frame was given, as the
            decoder received it (training: one call at t; "reference" inference: 2 calls, 20 then 0).
        noise: (B, N, T, 2) the noise added to the anchors (the GT in training with "gaussian"; the start itself at
            inference with "gaussian"), normalised units.
        anchor_index: (N,) the anchor each mode starts from (-1: none, the "gaussian" prior).
        prior: "anchors" or "gaussian" (what the losses supervise).
    """

    motion: MotionPlanOutput
    anchors: torch.Tensor
    plan_classification: List[torch.Tensor] = field(default_factory=list)
    plan_prediction: List[torch.Tensor] = field(default_factory=list)
    trajectories: Optional[torch.Tensor] = None
    logits: Optional[torch.Tensor] = None
    timesteps: Optional[torch.Tensor] = None
    labels: Tuple[int, ...] = ()
    call_labels: Optional[torch.Tensor] = None
    noise: Optional[torch.Tensor] = None
    anchor_index: Optional[torch.Tensor] = None
    prior: str = "anchors"


class DiffusionPlanningHead(MotionPlanningHead):
    """Part 1's head with the interaction layers named `interact_layers` (as the reference), plus `plan_pos_encoder`,
    `time_mlp` and the cascade `diff_layers` (shared across denoising steps).

    Args:
        motion_anchor, plan_anchor: as `MotionPlanningHead` ((C, K, T_m, 2), (3, K_e, T, 2) cumulative).
        instance_queue: part 1's `InstanceQueue`. interact_layers: `build_interact_layers(...)`.
        diff_layers: `DiffusionLayers`. embed_dims: D. num_det, num_map: attended detections / map elements.
        anchors: "gt_command" (the GT command's K_e anchors, the released code) or "all" (the 3 K_e together).
        t_trunc: training noise levels {0, ..., t_trunc - 1}. schedule: the `InferenceSchedule`.
        n_infer: noisy samples at inference (None: one per anchor); mode i starts from anchor i mod K.
        prior: "anchors" (DiffusionDrive) or "gaussian" (the vanilla diffusion policy: K noisy copies of the GT in
            training, t over {0, ..., t_trunc - 1}; inference from pure noise with a "ddim" schedule from t = 999).
    """

    def __init__(self, motion_anchor: np.ndarray, plan_anchor: np.ndarray, instance_queue: InstanceQueue,
                 interact_layers: nn.ModuleList, diff_layers: DiffusionLayers, embed_dims: int = 256,
                 num_det: int = 50, num_map: int = 10, anchors: str = "gt_command", t_trunc: int = 40,
                 schedule: Optional[InferenceSchedule] = None, n_infer: Optional[int] = None,
                 prior: str = "anchors"):
        super().__init__(motion_anchor, plan_anchor, instance_queue, interact_layers, embed_dims, num_det, num_map)
        self.interact_layers = self._modules.pop("layers")  # the reference's name; `layers` reads it (property)
        if not isinstance(self.interact_layers[-1], MotionStatusRefinement):
            raise InputError("interact_layers[-1]", "a MotionStatusRefinement", type(self.interact_layers[-1]).__name__)
        if anchors not in ANCHOR_MODES:
            raise InputError("diffusion anchors", f"one of {', '.join(ANCHOR_MODES)}", repr(anchors))
        self.diff_layers = diff_layers
        self.plan_pos_encoder = plan_pos_encoder(embed_dims, self.ego_fut_ts)
        self.time_mlp = time_mlp(embed_dims)
        self.normalizer = TrajectoryNormalizer()
        self.diffusion = TruncatedDiffusion()
        self.anchors, self.t_trunc, self.n_infer = anchors, t_trunc, n_infer
        self.schedule = schedule or inference_schedule("reference", 2, 8, t_trunc)
        check_prior(prior, self.schedule)
        self.prior = prior
        self._call_labels: List[torch.Tensor] = []  # (B,) per `decode` call of the current frame

    @property
    def num_modes(self) -> int:
        """N, the modes of an inference: `n_infer`, else one per anchor used (K_e, or 3 K_e with "all")."""
        if self.n_infer is not None:
            return self.n_infer
        return self.ego_fut_mode * (NUM_COMMANDS if self.anchors == "all" else 1)

    @property
    def layers(self) -> nn.ModuleList:  # type: ignore[override]
        """Part 1's forward iterates `self.layers`: the interaction layers."""
        return self.interact_layers

    # ----- context and anchors -------------------------------------------------------------------------------------

    def take_context(self, motion: MotionPlanOutput, feature_maps: Sequence[torch.Tensor], metas: Mapping[str, Any],
                     command: torch.Tensor) -> DecoderContext:
        """The decoder's keys from part 1's forward of the same frame: its selected agents (top detections + this
        frame's ego query; the ego anchor embed is the last key embed), map instances and plan queries."""
        navigation = self.select(motion.plan_query[:, 0], command)
        return DecoderContext(motion.agent_keys, motion.agent_key_embeds, motion.agent_key_embeds[:, -1:], navigation,
                              motion.map_keys, motion.map_key_embeds, feature_maps, metas["projection_mat"],
                              metas["image_wh"], motion.agent_key_mask, motion.map_key_mask)

    def select(self, per_command: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
        """(B, 3 K_e, ...) ordered by command -> (B, K, ...): the GT command's row ("gt_command") or all ("all")."""
        if self.anchors == "all":
            return per_command
        return select_command(per_command[:, None], command, self.ego_fut_mode)

    def anchor_steps(self, command: torch.Tensor) -> torch.Tensor:
        """(B, K, T, 2) per-step displacements of the anchors used (zero point prepended, differenced)."""
        steps = absolute_to_steps(self.plan_anchor).flatten(0, 1)  # (3 K_e, T, 2)
        return self.select(steps[None].expand(command.shape[0], -1, -1, -1), command)

    # ----- the decoder -----------------------------------------------------------------------------------------------

    def decode(self, traj: torch.Tensor, timesteps: torch.Tensor,
               ctx: DecoderContext) -> Tuple[List[torch.Tensor], List[torch.Tensor]]:
        """One call of the cascade: traj (B, N, T, 2) per-step displacements (m), timesteps (B,) labels ->
        per cascade layer cls (B, N) and reg (B, N, T, 2). Layer 1 pools at `traj`, layer k + 1 at layer k's reg
        (not detached: gradients reach the sampling locations)."""
        with section("denoise"):
            return self._decode(traj, timesteps, ctx)

    def _decode(self, traj: torch.Tensor, timesteps: torch.Tensor,
                ctx: DecoderContext) -> Tuple[List[torch.Tensor], List[torch.Tensor]]:
        b, n = traj.shape[:2]
        self._call_labels.append(timesteps.detach().long().cpu())
        h = self.plan_pos_encoder(sine_embedding(traj, WAYPOINT_EMBED_DIMS).flatten(-2))
        time_embed = self.time_mlp(timesteps.to(h))
        pool_at, cls_out, reg_out = traj, [], []
        for op, layer in zip(self.diff_layers.operation_order, self.diff_layers):
            if op == "traj_pooler":
                h = layer(h, pool_at.flatten(-2), torch.zeros_like(h), ctx.feature_maps, ctx.projection_mat,
                          ctx.image_wh)
            elif op == "agent_cross_gnn":
                h = self._graph(layer, h, ctx.feat_sel, ctx.feat_sel, ctx.ego_embed.expand(b, n, -1), ctx.embed_sel,
                                key_padding_mask=ctx.agent_mask)
            elif op == "map_cross_gnn":
                h = layer(h, ctx.map_feature, None, key_pos=ctx.map_embed, key_padding_mask=ctx.map_mask)
            elif op == "anchor_cross_gnn":
                h = layer(h, ctx.navigation)
            elif op == "modulation":
                h = layer(h, time_embed)
            elif op == "diff_refine":
                cls, pool_at = layer(h)
                cls_out.append(cls)
                reg_out.append(pool_at)
            else:  # self_attn, norm, ffn
                h = layer(h)
        return cls_out, reg_out

    # ----- training and inference ----------------------------------------------------------------------------------

    def forward(self, det: HeadOutput, map_out: HeadOutput, feature_maps: Sequence[torch.Tensor],  # type: ignore
                metas: Mapping[str, Any], anchor_encoder: nn.Module, mask: Optional[torch.Tensor],
                command: torch.Tensor, noise: Optional[torch.Tensor] = None,
                generator: Optional[torch.Generator] = None, timesteps: Optional[torch.Tensor] = None,
                gt_trajectory: Optional[torch.Tensor] = None) -> DiffusionPlanOutput:
        """One frame: part 1's interaction (queue updated), then one noisy decoder pass (training mode) or the
        inference schedule (eval mode).

        Args:
            det, map_out, feature_maps, metas, anchor_encoder, mask: as `MotionPlanningHead.forward`; metas also
                `projection_mat` (B, N_cam, 4, 4) and `image_wh` (B, N_cam, 2) for the trajectory pooler.
            command: (B,) long 0 right, 1 left, 2 straight (picks the anchors and navigation queries).
            noise: (B, N, T, 2) normalised noise (training N = K; inference N = n_infer), else drawn.
            generator: the CPU generator noise (and training timesteps) are drawn from (None: torch's global one).
            timesteps: (B,) training noise levels (else uniform over {0, ..., t_trunc - 1}).
            gt_trajectory: (B, T, 2) absolute GT waypoints (m): what the "gaussian" prior noises in training.
        """
        motion = super().forward(det, map_out, feature_maps, metas, anchor_encoder, mask)
        ctx = self.take_context(motion, feature_maps, metas, command)
        anchors = self.anchor_steps(command)
        self._call_labels = []
        if self.training:
            clean = anchors if self.prior == "anchors" else self.gt_copies(gt_trajectory, anchors)
            out = self.train_pass(motion, ctx, anchors, clean, noise, generator, timesteps)
        else:
            with section("sampling"):
                out = self.sample(motion, ctx, anchors, noise, generator)
        out.call_labels = torch.stack(self._call_labels, 1)
        return out

    def gt_copies(self, gt_trajectory: Optional[torch.Tensor], anchors: torch.Tensor) -> torch.Tensor:
        """(B, K, T, 2) per-step displacements of the GT, one copy per anchor slot (the "gaussian" prior's x0)."""
        if gt_trajectory is None:
            raise InputError("diffusion prior 'gaussian' in training", "the GT future 'ego_fut_trajs' (B, T, 2)",
                             "none", "train with the images or features loader (both carry the GT future)")
        return absolute_to_steps(gt_trajectory.to(anchors))[:, None].expand_as(anchors)

    def _noise(self, shape: Tuple[int, ...], noise: Optional[torch.Tensor], generator: Optional[torch.Generator],
               like: torch.Tensor) -> torch.Tensor:
        if noise is None:
            return torch.randn(shape, generator=generator).to(like)
        if tuple(noise.shape) != tuple(shape):
            raise InputError("diffusion start noise", f"shape {tuple(shape)} (samples x modes x steps x 2, "
                             "normalised units)", f"shape {tuple(noise.shape)}")
        return noise.to(like)

    def train_pass(self, motion: MotionPlanOutput, ctx: DecoderContext, anchors: torch.Tensor, x0: torch.Tensor,
                   noise: Optional[torch.Tensor] = None, generator: Optional[torch.Generator] = None,
                   timesteps: Optional[torch.Tensor] = None) -> DiffusionPlanOutput:
        """Noisy trajectories clamp(add_noise(norm(x0), eps, t), -1, 1), t per sample, denormalised, one decoder
        call; x0 (B, K, T, 2) (the anchors, or the GT copies of the "gaussian" prior)."""
        b, k = anchors.shape[:2]
        if timesteps is None:
            t = training_timesteps(b, self.t_trunc, anchors.device, generator)
        else:
            t = checked_timesteps(timesteps, b).to(anchors.device)
        eps = self._noise(tuple(x0.shape), noise, generator, x0)
        noisy = self.diffusion.add_noise(self.normalizer.normalize(x0), eps, t).clamp(-1.0, 1.0)
        cls, reg = self.decode(self.normalizer.denormalize(noisy), t, ctx)
        return DiffusionPlanOutput(motion, anchors, cls, reg, reg[-1], self.output_logits(cls[-1]),
                                   t.to(anchors.device), noise=eps, anchor_index=self.start_index(k, k, anchors),
                                   prior=self.prior)

    def output_logits(self, logits: torch.Tensor) -> torch.Tensor:
        """The logits that rank the modes: the last layer's, or zeros with the "gaussian" prior (its cls branch
        has no loss, so no mode is preferred: top-1 is the first sample that the collision rescoring keeps)."""
        return logits if self.prior == "anchors" else torch.zeros_like(logits)

    def start_index(self, n: int, k: int, like: torch.Tensor) -> torch.Tensor:
        """(N,) the anchor each mode starts from: i mod K, or -1 (none) with the "gaussian" prior."""
        index = torch.arange(n, device=like.device)
        return index % k if self.prior == "anchors" else torch.full_like(index, -1)

    def sample(self, motion: MotionPlanOutput, ctx: DecoderContext, anchors: torch.Tensor,
               noise: Optional[torch.Tensor] = None,
               generator: Optional[torch.Generator] = None) -> DiffusionPlanOutput:
        """The inference schedule: N = n_infer modes (anchor i mod K each) noised to `start_t` (the "gaussian"
        prior: the noise itself, whatever the anchors), then one decoder call per label (input: the sample clamped
        to [-1, 1], denormalised) and a DDIM step on the last layer's normalised regression."""
        b, k = anchors.shape[:2]
        n = self.num_modes
        index = self.start_index(n, k, anchors)
        eps = at_least_fp32(self._noise((b, n) + tuple(anchors.shape[2:]), noise, generator, anchors))
        s = self.schedule
        sample = eps
        with fp32(anchors):
            if self.prior == "anchors":
                start = self.normalizer.normalize(at_least_fp32(anchors[:, index]))
                sample = self.diffusion.add_noise(start, eps, torch.full((b,), s.start_t))
        cls: List[torch.Tensor] = []
        reg: List[torch.Tensor] = []
        for label, target in zip(s.labels, s.targets):
            with fp32(anchors):
                traj = self.normalizer.denormalize(sample.clamp(-1.0, 1.0))
            cls, reg = self.decode(traj, torch.full((b,), label, device=anchors.device), ctx)
            with fp32(anchors):
                sample = self.diffusion.step(self.normalizer.normalize(at_least_fp32(reg[-1])), label, sample, target)
        out = at_least_fp32(reg[-1]) if s.raw_output else self.normalizer.denormalize(sample)
        return DiffusionPlanOutput(motion, anchors, cls, reg, out, self.output_logits(cls[-1]), labels=s.labels,
                                   noise=eps, anchor_index=index, prior=self.prior)


def fp32(like: torch.Tensor) -> Any:
    """Autocast off on ``like``'s device: the DDIM arithmetic (noise, normalisation, steps) stays in float32 under
    ``--amp`` (its small noise levels do not survive fp16)."""
    return torch.autocast(device_type=like.device.type, enabled=False)


def build_diffusion_head(motion_anchor: np.ndarray, plan_anchor: np.ndarray, embed_dims: int = 256,
                         num_heads: int = 8, dropout: float = 0.1, num_layers: int = 3, queue_length: int = 4,
                         tracking_threshold: float = 0.2, feature_map_scale=(8, 22), num_det: int = 50,
                         num_map: int = 10, num_groups: int = 8, num_levels: int = 4, num_cams: int = 6,
                         num_cascade: int = 2, map_cross_attention: bool = False, anchors: str = "gt_command",
                         t_trunc: int = 40, schedule: Optional[InferenceSchedule] = None,
                         n_infer: Optional[int] = None, prior: str = "anchors",
                         ego_anchor_speed: str = "predicted", ego_status_embed: bool = False) -> DiffusionPlanningHead:
    """DiffusionDrive's `motion_plan_head` (defaults: the released nuScenes model); anchors already shape-checked."""
    fut_mode, fut_ts = motion_anchor.shape[1:3]
    ego_fut_ts = plan_anchor.shape[2]
    interact = build_interact_layers(motion_operation_order(num_layers), embed_dims, num_heads, dropout, fut_ts,
                                     fut_mode)
    builders = diffusion_layer_builders(embed_dims, num_heads, dropout, num_groups, num_levels, num_cams,
                                        ego_fut_ts)
    diff = DiffusionLayers(diffusion_operation_order(num_cascade, map_cross_attention), builders)
    queue = InstanceQueue(embed_dims, queue_length, tracking_threshold, feature_map_scale,
                          ego_anchor_speed=ego_anchor_speed, ego_status_embed=ego_status_embed)
    return DiffusionPlanningHead(motion_anchor, plan_anchor, queue, interact, diff, embed_dims, num_det, num_map,
                                 anchors, t_trunc, schedule, n_infer, prior)
