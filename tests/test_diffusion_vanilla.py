"""The vanilla diffusion policy (`prior="gaussian"`, the paper's roadmap row) on DiffusionDrive's decoder, known
answers: 20 decoder calls labelled with the actual noise levels 999, 949, ..., 49, each DDIM step landing at the
next; the start is the noise itself, whatever the anchors; training noises copies of the GT at t over all 1000
steps; the loss is the L1 of every mode (no classification, zero logits); the config refuses a truncated schedule."""
import dataclasses
import os

import numpy as np
import pytest
import torch

from ddeval.config import load_config
from ddeval.errors import InputError
from ddeval_plugins.diffusion_planning.head import build_diffusion_head
from ddeval_plugins.diffusion_planning.losses import diffusion_head_losses, every_mode_loss
from ddeval_plugins.diffusion_planning.schedule import inference_schedule
from ddeval_plugins.motion_planning.losses import absolute_to_steps
from ddeval_plugins.motion_planning.mode_queries import init_motion_anchors, init_plan_anchors
from engine_utils import ROOT, torch_threads
from test_diffusion_head import INDICES, B, C, D, K, T, Recorder, _batch, _inputs
from test_diffusion_schedule import alpha_bar

LABELS = list(range(999, 0, -50))  # 999, 949, ..., 49


def _vanilla(n_infer=20, plan_anchor=None, **kw):
    torch.manual_seed(0)
    anchors = init_plan_anchors(K, T) if plan_anchor is None else plan_anchor
    return build_diffusion_head(init_motion_anchors(C, 5, 4), anchors, D, num_heads=4, dropout=0.0, num_layers=1,
                                feature_map_scale=(4, 8), num_det=3, num_map=2, num_groups=4, num_levels=2,
                                num_cams=2, t_trunc=1000, schedule=inference_schedule("ddim", 20, 999, 1000),
                                n_infer=n_infer, prior="gaussian", **kw)


def _run(head, **kw):
    return head(*_inputs(), torch.tensor((2, 0)), **kw)


@pytest.fixture(autouse=True)
def one_thread():
    with torch_threads(1):
        yield


def test_twenty_ddim_calls_labelled_with_the_noise_levels_from_pure_noise():
    head = _vanilla().eval()
    labels, pooled = Recorder(head.time_mlp), Recorder(head.diff_layers[0].kps_generator)
    refine = Recorder(head.diff_layers[-1], inputs=False)
    noise = torch.randn(B, 20, T, 2, generator=torch.Generator().manual_seed(3))
    out = _run(head, noise=noise)
    assert [c[0].tolist() for c in labels.calls] == [[t] * B for t in LABELS] and list(out.labels) == LABELS
    assert out.anchor_index.tolist() == [-1] * 20 and out.trajectories.shape == (B, 20, T, 2)
    norm, sample = head.normalizer, noise.double()  # the start is the noise itself (level 999)
    for i, (label, target) in enumerate(zip(LABELS, LABELS[1:] + [-1])):
        assert torch.allclose(pooled.calls[i][0].double(), norm.denormalize(sample.clamp(-1, 1)).flatten(-2),
                              atol=1e-3), label
        pred = norm.normalize(refine.calls[i][1].double())
        eps = (sample - alpha_bar(label) ** 0.5 * pred) / (1 - alpha_bar(label)) ** 0.5
        ab_next = alpha_bar(target) if target >= 0 else 1.0
        sample = ab_next ** 0.5 * pred.clamp(-1, 1) + (1 - ab_next) ** 0.5 * eps
    assert torch.allclose(out.trajectories.double(), norm.denormalize(sample), atol=1e-4)
    assert torch.equal(out.logits, torch.zeros(B, 20))  # no learnt score: no mode preferred


def test_the_start_does_not_depend_on_the_anchors():
    noise = torch.randn(B, 20, T, 2, generator=torch.Generator().manual_seed(4))
    first_inputs = []
    for anchors in (init_plan_anchors(K, T), 3.0 * init_plan_anchors(K, T) + 1.0):
        head = _vanilla(plan_anchor=anchors).eval()
        pooled = Recorder(head.diff_layers[0].kps_generator)
        _run(head, noise=noise)
        first_inputs.append(pooled.calls[0][0])
    assert torch.equal(first_inputs[0], first_inputs[1])
    assert torch.equal(first_inputs[0], _vanilla().normalizer.denormalize(noise.clamp(-1, 1)).flatten(-2))


def test_training_noises_the_gt_over_all_1000_steps():
    head = _vanilla().train()
    batch = _batch()
    gt = absolute_to_steps(batch["ego_fut_trajs"])
    pooled = Recorder(head.diff_layers[0].kps_generator)
    noise = torch.randn(B, K, T, 2, generator=torch.Generator().manual_seed(5))
    t = torch.tensor([999, 500])
    out = _run(head, noise=noise, timesteps=t, gt_trajectory=batch["ego_fut_trajs"])
    x0 = head.normalizer.normalize(gt.double())[:, None]
    ab = torch.tensor([alpha_bar(999), alpha_bar(500)], dtype=torch.float64)[:, None, None, None]
    noisy = (ab.sqrt() * x0 + (1 - ab).sqrt() * noise.double()).clamp(-1, 1)
    assert torch.allclose(pooled.calls[0][0].double(), head.normalizer.denormalize(noisy).flatten(-2), atol=1e-4)
    assert out.noise.shape == (B, K, T, 2) and out.anchor_index.tolist() == [-1] * K
    drawn = torch.cat([_run(head, gt_trajectory=batch["ego_fut_trajs"],
                            generator=torch.Generator().manual_seed(s)).timesteps for s in range(40)])
    assert drawn.min() >= 0 and drawn.max() <= 999 and (drawn >= 40).float().mean() > 0.8  # not truncated
    with pytest.raises(InputError, match="expected the GT future 'ego_fut_trajs'"):
        _run(head)


def test_every_mode_is_regressed_to_the_gt_without_classification():
    target = torch.tensor([[[0.0, 1.0], [0.5, 2.0]]])
    reg = target[:, None].repeat(1, 3, 1, 1)
    reg[0, 1, 0, 0] += 1.2  # one mode off by 1.2 m laterally at step 0
    assert torch.isclose(every_mode_loss(reg, target, torch.ones(1, 2)), torch.tensor(1.2 / 12))
    assert every_mode_loss(reg, target, torch.tensor([[0.0, 1.0]])) == 0  # that step masked
    head = _vanilla().train()
    losses, _ = diffusion_head_losses(_run(head, gt_trajectory=_batch()["ego_fut_trajs"]), INDICES, _batch())
    assert {k for k in losses if k.startswith("loss_diff_")} == {"loss_diff_reg_0", "loss_diff_reg_1"}
    sum(losses.values()).backward()
    assert head.diff_layers[-1].plan_reg_branch[0].weight.grad.abs().sum() > 0
    assert head.diff_layers[-1].plan_cls_branch[0].weight.grad is None  # no loss reaches the scores


def test_the_config_needs_a_ddim_schedule_from_pure_noise():
    exp = load_config(os.path.join(ROOT, "configs", "tiny_stage2_vanilla_dp.py"))
    m = exp.model
    assert (m.prior, m.t_trunc, m.schedule, m.t_start, m.steps, m.n_infer) == ("gaussian", 1000, "ddim", 999, 20, 20)
    assert m.inference_schedule().labels == tuple(LABELS) and exp.train.find_unused_parameters
    for bad in ({"schedule": "reference"}, {"t_start": 499, "steps": 10}):
        problems = dataclasses.replace(m, **bad).validate()
        assert any("prior 'gaussian'" in p and "t_start=999" in p for p in problems), problems
    assert any(p.startswith("prior: expected one of anchors, gaussian") for p in
               dataclasses.replace(m, prior="uniform").validate())
    with pytest.raises(InputError, match="schedule 'ddim' with t_start 999"):
        build_diffusion_head(np.zeros((C, 5, 4, 2)), np.zeros((3, K, T, 2)), D, num_heads=4, prior="gaussian")
