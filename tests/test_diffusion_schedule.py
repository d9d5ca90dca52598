"""DiffusionDrive's schedule and normaliser, known answers: diffusers' DDIMScheduler against spec §3.4's table and an
independent alpha-bar; the normaliser's round trip and clamps; add_noise at a fixed seed; both inference schedules'
timestep labels for 1, 2 and 3 steps; bad settings refused."""
import numpy as np
import pytest
import torch

from ddeval.config import load_config
from ddeval.errors import InputError
from ddeval_plugins.diffusion_planning.normalize import TrajectoryNormalizer
from ddeval_plugins.diffusion_planning.schedule import TruncatedDiffusion, build_scheduler, inference_schedule
from engine_utils import ROOT


def alpha_bar(t):
    """Scaled-linear betas (sqrt-linspace of 1e-4 .. 0.02 over 1000 steps, squared), cumulative product, float64."""
    betas = np.linspace(1e-4 ** 0.5, 0.02 ** 0.5, 1000) ** 2
    return np.cumprod(1 - betas)[t]


@pytest.mark.parametrize("t, sqrt_ab, sigma", [(0, 0.99995, 0.0100), (8, 0.99950, 0.0316), (19, 0.99873, 0.0504),
                                               (20, 0.99865, 0.0519), (39, 0.99680, 0.0799)])
def test_scheduler_matches_the_spec_table(t, sqrt_ab, sigma):
    ab = build_scheduler().alphas_cumprod[t].double()
    assert abs(ab.sqrt().item() - sqrt_ab) < 5e-6 and abs((1 - ab).sqrt().item() - sigma) < 5e-5
    assert abs(ab.item() - alpha_bar(t)) < 1e-6


def test_scheduler_settings():
    cfg = build_scheduler().config
    assert (cfg.num_train_timesteps, cfg.beta_schedule, cfg.prediction_type) == (1000, "scaled_linear", "sample")
    assert cfg.clip_sample and cfg.clip_sample_range == 1.0 and cfg.set_alpha_to_one and cfg.steps_offset == 0


def test_normalizer_round_trip_and_clamps():
    norm = TrajectoryNormalizer()
    x = torch.tensor([[1.5, 3.55], [-3.0, -0.5], [3.0, 7.6], [0.3, 1.0]])
    assert torch.allclose(norm.normalize(x), torch.tensor([[0.5, 0.0], [-1.0, -1.0], [1.0, 1.0],
                                                           [0.1, (1.0 + 0.5) / 8.1 * 2 - 1]]), atol=1e-6)
    assert torch.allclose(norm.denormalize(norm.normalize(x)), x, atol=1e-5)
    out = norm.normalize(torch.tensor([[4.0, 8.0], [-5.0, -1.0]]))
    assert out.tolist() == [[1.0, 1.0], [-1.0, -1.0]]
    assert torch.allclose(norm.denormalize(torch.tensor([[1.0, 1.0], [-1.0, -1.0]])),
                          torch.tensor([[3.0, 7.6], [-3.0, -0.5]]))
    assert norm.state_dict() == {}


def test_add_noise_at_a_fixed_seed():
    torch.manual_seed(0)
    x0, eps = torch.rand(3, 6, 6, 2) * 2 - 1, torch.randn(3, 6, 6, 2)
    t = torch.tensor([0, 8, 39])
    out = TruncatedDiffusion().add_noise(x0, eps, t)
    ab = torch.tensor(alpha_bar(t.numpy()), dtype=torch.float64)[:, None, None, None]
    assert torch.allclose(out.double(), ab.sqrt() * x0.double() + (1 - ab).sqrt() * eps.double(), atol=1e-5)
    torch.manual_seed(0)
    again = TruncatedDiffusion().add_noise(torch.rand(3, 6, 6, 2) * 2 - 1, torch.randn(3, 6, 6, 2), t)
    assert torch.equal(out, again)  # the seed fixes the noisy sample


@pytest.mark.parametrize("steps, reference, ddim", [(1, (0,), (8,)), (2, (20, 0), (8, 3)), (3, (27, 13, 0), (8, 5, 2))])
def test_inference_schedule_labels(steps, reference, ddim):
    ref = inference_schedule("reference", steps, 8, 40)
    assert ref.start_t == 8 and ref.labels == reference and ref.raw_output
    assert ref.targets == tuple(t - 1 for t in reference)  # set_timesteps(1000): one level down, whatever the noise
    dd = inference_schedule("ddim", steps, 8, 40)
    assert dd.start_t == 8 and dd.labels == ddim and not dd.raw_output
    assert dd.targets == ddim[1:] + (-1,)  # each call lands at the next label, the last at the clean sample


def test_ddim_step_lands_at_its_target():
    diff = TruncatedDiffusion()
    torch.manual_seed(1)
    x0, sample = torch.rand(2, 6, 2) * 2 - 1, torch.randn(2, 6, 2)
    out = diff.step(x0, 8, sample, 3)
    eps = (sample.double() - alpha_bar(8) ** 0.5 * x0.double()) / (1 - alpha_bar(8)) ** 0.5
    assert torch.allclose(out.double(), alpha_bar(3) ** 0.5 * x0.double() + (1 - alpha_bar(3)) ** 0.5 * eps,
                          atol=1e-5)
    assert torch.allclose(diff.step(x0 * 3, 3, sample, -1), (x0 * 3).clamp(-1, 1))  # clean: the clipped x0


def test_vanilla_diffusion_policy_schedule_and_bad_settings():
    dp = inference_schedule("ddim", 20, 999, 1000)
    assert dp.labels == tuple(range(999, 0, -50)) and dp.targets[-1] == -1
    with pytest.raises(InputError, match="at most t_start"):
        inference_schedule("ddim", 10, 8, 40)
    with pytest.raises(InputError, match="one of reference, ddim"):
        inference_schedule("euler", 2, 8, 40)
    with pytest.raises(Exception, match="anchors: expected one of gt_command, all"):
        load_config(f"{ROOT}/configs/tiny_stage2_diffusion.py", ["model.anchors=best"])
    with pytest.raises(Exception, match="steps / t_start: ddim schedule steps"):
        load_config(f"{ROOT}/configs/tiny_stage2_diffusion.py", ["model.schedule=ddim", "model.steps=12"])
