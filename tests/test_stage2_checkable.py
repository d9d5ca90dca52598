"""Stage 2 checkable from outside without hooks (issue 18): DiffusionDrive keeps its 3 command rows, the decoder
calls and their labels per frame; the motion head's raw per-slot outputs and decoded queue behind a flag; the
training timesteps from a batch field; every head's target assignment after a `loss` call."""
import math
import os

import pytest
import torch
import torch.nn.functional as F

from ddeval.errors import InputError
from ddeval_plugins.motion_planning.instance_queue import EGO_SIZE
from engine_utils import ROOT, torch_threads
from test_motion_planning_model import _batch, tiny

SPARSEDRIVE = os.path.join(ROOT, "configs", "tiny_stage2.py")
DIFFUSION = os.path.join(ROOT, "configs", "tiny_stage2_diffusion.py")


@pytest.fixture(autouse=True)
def one_thread():
    with torch_threads(1):
        yield


def _model(config, *overrides):
    torch.manual_seed(0)
    return tiny(config, *overrides).model.build()


def _count_calls(head):
    """Wrap the head's decoder to count its calls independently of what the head records."""
    calls = []
    decode = head.decode

    def counted(traj, timesteps, ctx):
        calls.append(timesteps.tolist())
        return decode(traj, timesteps, ctx)

    head.decode = counted
    return calls


@pytest.mark.parametrize("overrides, labels", [((), [20, 0]), (("model.schedule=ddim", "model.steps=3"), [8, 5, 2])])
def test_diffusion_prediction_keeps_every_command_row_and_its_decoder_calls(overrides, labels):
    model = _model(DIFFUSION, *overrides).eval()
    calls = _count_calls(model.motion_plan_head)
    pred = model(_batch())
    extras = pred.plan.extras
    n = pred.plan.candidates.shape[1]
    assert extras["all_candidates"].shape == (1, 3, n, 6, 2) and extras["all_scores"].shape == (1, 3, n)
    for row in range(3):  # the N modes tiled into the 3 rows (as the reference tiles its 6 into 18)
        assert torch.equal(extras["all_candidates"][:, row], pred.plan.candidates)
    assert torch.equal(extras["all_scores"][:, 2], pred.plan.scores)  # the command row (straight): rescored
    assert torch.equal(extras["all_scores"][:, 0], extras["all_scores"][:, 1])  # the others: not rescored
    assert calls == [[label] for label in labels]
    assert extras["decoder_calls"].tolist() == [len(labels)]
    assert extras["timestep_labels"].tolist() == [labels]


def test_raw_motion_outputs_only_when_asked():
    assert "raw" not in _model(SPARSEDRIVE).eval()(_batch()).extras  # off by default
    model = _model(SPARSEDRIVE, "model.raw_outputs=True").eval()
    frame = _batch(0.0)  # (its images are drawn once)
    first, second = model(frame), model(_batch(0.5))
    raw = first.extras["raw"]
    a, k = 60, 6  # detection slots, motion modes of the tiny config
    assert raw["motion_classification"].shape == (1, a, k) and raw["motion_prediction"].shape == (1, a, k, 12, 2)
    assert raw["period"].tolist() == [[1] * a] and raw["ego_period"].tolist() == [[1]]
    assert raw["queue_boxes"].shape == (1, a + 1, 1, 10) and not raw["queue_mask"].any()
    # the ego's queued box after a reset: the fixed ego anchor (centre (0, 0.5, -1.06), ego size, heading +y, v 0)
    ego = torch.tensor([0.0, 0.5, -1.84 + 0.78, *EGO_SIZE, math.pi / 2, 0.0, 0.0, 0.0])
    torch.testing.assert_close(raw["queue_boxes"][0, -1, 0], ego)
    # the decoded forecasts are rows of the raw slots: cumsum of the displacements (+ the box centre)
    probs = first.extras["motion"][0]["probabilities"]
    slots = raw["motion_classification"][0].sigmoid()
    assert all(any(torch.equal(p, s) for s in slots) for p in probs[:5])
    raw2 = second.extras["raw"]
    assert raw2["queue_boxes"].shape == (1, a + 1, 2, 10) and raw2["ego_period"].tolist() == [[2]]
    model.reset()  # the same frame again gives the same raw outputs
    assert torch.equal(model(frame).extras["raw"]["motion_prediction"], raw["motion_prediction"])


def test_diffusion_training_timesteps_from_the_batch():
    model = _model(DIFFUSION).train()
    calls = _count_calls(model.motion_plan_head)
    noise = torch.randn(1, 6, 6, 2)
    torch.manual_seed(1)
    at7 = model.loss({**_batch(), "plan_noise": noise, "plan_timesteps": torch.tensor([7])})
    assert model.last_assignment["timesteps"].tolist() == [7] and calls == [[7]]
    model.reset()
    torch.manual_seed(1)
    again = model.loss({**_batch(), "plan_noise": noise, "plan_timesteps": torch.tensor([7])})
    assert all(torch.equal(at7[name], again[name]) for name in at7)
    model.reset()
    torch.manual_seed(1)
    at30 = model.loss({**_batch(), "plan_noise": noise, "plan_timesteps": torch.tensor([30])})
    assert not torch.equal(at7["loss_diff_reg_0"], at30["loss_diff_reg_0"])
    for bad, found in ((torch.tensor([7.0]), "torch.float32 of shape"),
                       (torch.tensor([7, 8]), r"torch.int64 of shape \(2,\)"),
                       (torch.tensor([1000]), r"\[1000, 1000\]")):
        model.reset()
        with pytest.raises(InputError, match=rf"batch\['plan_timesteps'\]\): expected .*found {found}"):
            model.loss({**_batch(), "plan_timesteps": bad})


def _two_agents(batch):
    """The one-box batch with a second GT box (both with futures) so the matches have more than one pair."""
    box = torch.tensor([[5.0, 10.0, -1.0, 4.0, 2.0, 1.5, 0.3, 1.0, 0.0], [-6.0, 15.0, -1.0, 1.0, 1.0, 1.8, 0.0, 0, 0]])
    return {**batch, "gt_bboxes_3d": [box], "gt_labels_3d": [torch.tensor([0, 8])],
            "agent_fut_offsets": [torch.ones(2, 12, 2)], "agent_fut_masks": [torch.ones(2, 12)]}


@pytest.mark.parametrize("config", [SPARSEDRIVE, DIFFUSION])
def test_every_target_assignment_is_kept_after_a_loss_call(config):
    model = _model(config).train()
    seen = []
    perceive = model.perceive
    model.perceive = lambda batch: seen.append(perceive(batch)) or seen[-1]  # the test's view of the pass
    model.loss(_two_agents(_batch()))
    got = model.last_assignment
    out = seen[-1]
    assert len(got["det_indices"]) == len(got["map_indices"]) == len(got["map_permutation"]) == 2  # decoder layers
    for layer, indices in enumerate(got["det_indices"]):  # the det matches, recomputed per layer
        cls, pred = out.det.classification[layer], out.det.prediction[layer]
        again = model.det_head.target.sample(cls, pred[..., :10], [torch.tensor([0, 8])],
                                             [_two_agents(_batch())["gt_bboxes_3d"][0]])[3]
        assert [t.tolist() for t in indices[0]] == [t.tolist() for t in again[0]] and len(indices[0][0]) == 2
    (pi, gi), = [got["map_indices"][-1][0]]
    perm = got["map_permutation"][-1][0]
    assert len(pi) == len(gi) == len(perm) == 1
    # the GT orderings are [line, reversed] x 19: the first of the two whose ROI-normalised smooth L1 is lower
    line = _batch()["gt_map_pts"][0][0, :2]
    roi = torch.tensor([30.0, 60.0])
    pts = out.map.prediction[-1][0, pi[0]].reshape(20, 2)
    costs = [F.smooth_l1_loss((pts + roi / 2) / (roi + 1e-5), (o + roi / 2) / (roi + 1e-5), beta=0.01) for o in line]
    assert int(perm[0]) == int(torch.stack(costs).argmin())
    motion = got["motion_mode"][-1]
    matched = got["det_indices"][-1][0][0]
    assert motion.shape == (1, 60) and set((motion[0] >= 0).nonzero().flatten().tolist()) == set(matched.tolist())
    plan = got["plan_mode"][-1] if config == SPARSEDRIVE else got["plan_positive"]
    assert plan.shape == (1,) and 0 <= int(plan) < 6
