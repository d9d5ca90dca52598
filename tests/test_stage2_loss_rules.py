"""Stage 2's training losses and positive modes against an independent computation of the reference's rules
(spec/model.md §2.6, §3.6; issue 18): float64 numpy loops over the head outputs of a `loss` call (tiny configs,
2 samples, several agents, masked steps). Motion and SparseDrive planning pick their targets from the predictions,
DiffusionDrive its positive from the anchors; the plan L1 is over per-step displacements, averaged over all
T x 2 numbers of every sample (masked steps in the denominator); focal losses without an average factor are
averaged over B x K elements; those with one (motion: the matched count) add float32 eps to it."""
import os

import numpy as np
import pytest
import torch

from engine_utils import ROOT, torch_threads
from test_motion_planning_model import H, W, tiny
from test_sparse_perception_model import _fake_batch

SPARSEDRIVE = os.path.join(ROOT, "configs", "tiny_stage2.py")
DIFFUSION = os.path.join(ROOT, "configs", "tiny_stage2_diffusion.py")
EPS = float(np.finfo(np.float32).eps)
ALPHA, GAMMA = 0.25, 2.0


@pytest.fixture(autouse=True)
def one_thread():
    with torch_threads(1):
        yield


def _batch():
    """Two frames: 3 and 2 GT agents with 12-step futures (one fully masked, others cut short), ego futures (the
    second masked after 4 steps), commands straight / right."""
    b = _fake_batch(b=2, w=W, h=H)
    g = torch.Generator().manual_seed(4)
    boxes = [torch.tensor([[5.0, 10.0, -1.0, 4.0, 2.0, 1.5, 0.3, 1.0, 0.0], [-6.0, 15.0, -1.0, 1.0, 1.0, 1.8, 0, 0, 0],
                           [2.0, -8.0, -1.0, 4.5, 1.9, 1.6, 1.2, 0.0, 2.0]]),
             torch.tensor([[0.0, 12.0, -1.0, 4.0, 2.0, 1.5, 0.0, 0, 0], [8.0, 3.0, -1.0, 0.6, 0.6, 1.7, 0, 0, 0]])]
    masks = [torch.ones(3, 12), torch.ones(2, 12)]
    masks[0][1] = 0  # no future at all
    masks[0][2, 7:] = 0
    masks[1][1, 3:] = 0
    ego = torch.cumsum(torch.rand(2, 6, 2, generator=g) * torch.tensor([0.6, 3.0]) + torch.tensor([-0.3, 1.0]), 1)
    b.update({"gt_bboxes_3d": boxes, "gt_labels_3d": [torch.tensor([0, 8, 0]), torch.tensor([0, 7])],
              "agent_fut_offsets": [torch.randn(3, 12, 2, generator=g), torch.randn(2, 12, 2, generator=g)],
              "agent_fut_masks": masks, "ego_fut_trajs": ego,
              "ego_fut_masks": torch.tensor([[1.0] * 6, [1.0] * 4 + [0.0] * 2]), "command": torch.tensor([2, 0]),
              "ego_status": torch.randn(2, 10, generator=g), "plan_noise": torch.randn(2, 6, 6, 2, generator=g),
              "plan_timesteps": torch.tensor([3, 27])})
    return b


def _loss_call(config):
    """A `loss` call with the head outputs captured (the test's view of the forward), all in float64 numpy."""
    torch.manual_seed(0)
    model = tiny(config).model.build().train()
    seen = []
    forward = model.motion_plan_head.forward
    model.motion_plan_head.forward = lambda *a, **kw: seen.append(forward(*a, **kw)) or seen[-1]
    batch = _batch()
    losses = {k: float(v.detach()) for k, v in model.loss(batch).items()}
    return model, batch, losses, seen[-1]


def _np(x):
    return x.detach().double().numpy()


def _focal(logits, positive, weight):
    """Summed sigmoid focal loss of one row of logits (K,) with a one-hot target at `positive`, times weight."""
    total = 0.0
    for j, x in enumerate(logits):
        p = 1.0 / (1.0 + np.exp(-x))
        if j == positive:
            total += -ALPHA * (1 - p) ** GAMMA * np.log(p)
        else:
            total += -(1 - ALPHA) * p ** GAMMA * np.log(1 - p)
    return total * weight


def _closest(candidates, gt_steps, mask):
    """argmin_k mean_t(|cumsum(candidate_k) - cumsum(gt)|_2 mask_t): candidates (K, T, 2) and gt (T, 2) per-step."""
    gt_pos = np.cumsum(gt_steps, 0)
    dist = [np.mean(np.linalg.norm(np.cumsum(c, 0) - gt_pos, axis=-1) * mask) for c in candidates]
    return int(np.argmin(dist))


def _motion_reference(cls, reg, matches, batch):
    """Motion cls / reg x0.2 (sum / (num_pos + eps)) and the positive mode of every slot (-1: none)."""
    b, a = cls.shape[:2]
    modes = -np.ones((b, a), dtype=np.int64)
    num_pos = max(sum(len(pi) for pi, _ in matches), 1)
    cls_sum = reg_sum = 0.0
    for i, (pi, gi) in enumerate(matches):
        for slot, g in zip(pi.tolist(), gi.tolist()):
            gt = _np(batch["agent_fut_offsets"][i][g])
            mask = _np(batch["agent_fut_masks"][i][g])
            if not mask.any():
                continue
            mode = _closest(reg[i, slot], gt, mask)
            modes[i, slot] = mode
            cls_sum += _focal(cls[i, slot], mode, 1.0)
            reg_sum += (np.abs(np.cumsum(reg[i, slot, mode], 0) - np.cumsum(gt, 0)) * mask[:, None]).sum()
    return cls_sum / (num_pos + EPS) * 0.2, reg_sum / (num_pos + EPS) * 0.2, modes


def _plan_reference(cls, reg, positive, batch):
    """Plan focal x0.5 (mean over B K) and per-step L1 x1.0 (mean over B T 2) at the given positives."""
    b, k, t = reg.shape[:3]
    cls_sum = reg_sum = 0.0
    for i in range(b):
        gt = np.diff(_np(batch["ego_fut_trajs"][i]), axis=0, prepend=np.zeros((1, 2)))
        mask = _np(batch["ego_fut_masks"][i])
        cls_sum += _focal(cls[i], positive[i], float(mask.any()))
        reg_sum += (np.abs(reg[i, positive[i]] - gt) * mask[:, None]).sum()
    return cls_sum / (b * k) * 0.5, reg_sum / (b * t * 2)


def _ego_steps(batch, i):
    gt = np.diff(_np(batch["ego_fut_trajs"][i]), axis=0, prepend=np.zeros((1, 2)))
    return gt, _np(batch["ego_fut_masks"][i])


def _check_motion(model, batch, losses, motion):
    matches = model.last_assignment["det_indices"][-1]
    cls, reg = _np(motion.motion_classification[-1]), _np(motion.motion_prediction[-1])
    want_cls, want_reg, want_modes = _motion_reference(cls, reg, matches, batch)
    assert sum(len(pi) for pi, _ in matches) == 5  # every GT agent is matched (5 GT < 60 slots)
    np.testing.assert_allclose(losses["loss_motion_cls_0"], want_cls, rtol=1e-5)
    np.testing.assert_allclose(losses["loss_motion_reg_0"], want_reg, rtol=1e-5)
    assert model.last_assignment["motion_mode"][-1].tolist() == want_modes.tolist()
    assert (want_modes >= 0).sum() == 4  # the agent without a future has no positive


def _check_status(batch, losses, status):
    want = np.abs(_np(status[:, 0]) - _np(batch["ego_status"])).mean()
    np.testing.assert_allclose(losses["loss_plan_status_0"], want, rtol=1e-5)


def test_sparsedrive_losses_and_positives_follow_the_reference_rules():
    model, batch, losses, mp = _loss_call(SPARSEDRIVE)
    _check_motion(model, batch, losses, mp)
    _check_status(batch, losses, mp.plan_status[-1])
    k = 6
    cls_all, reg_all = _np(mp.plan_classification[-1][:, 0]), _np(mp.plan_prediction[-1][:, 0])
    command = batch["command"].tolist()
    cls = np.stack([cls_all[i, c * k:(c + 1) * k] for i, c in enumerate(command)])
    reg = np.stack([reg_all[i, c * k:(c + 1) * k] for i, c in enumerate(command)])
    positive = [_closest(reg[i], *_ego_steps(batch, i)) for i in range(2)]  # from the predictions
    want_cls, want_reg = _plan_reference(cls, reg, positive, batch)
    np.testing.assert_allclose(losses["loss_plan_cls_0"], want_cls, rtol=1e-5)
    np.testing.assert_allclose(losses["loss_plan_reg_0"], want_reg, rtol=1e-5)
    assert model.last_assignment["plan_mode"][-1].tolist() == positive


def test_diffusiondrive_losses_and_positives_follow_the_reference_rules():
    model, batch, losses, dp = _loss_call(DIFFUSION)
    _check_motion(model, batch, losses, dp.motion)
    _check_status(batch, losses, dp.motion.plan_status[-1])
    anchors = model.motion_plan_head.plan_anchor.double().numpy()  # (3, K, T, 2) cumulative
    steps = np.diff(anchors, axis=2, prepend=np.zeros(anchors.shape[:2] + (1, 2)))
    command = batch["command"].tolist()
    positive = [_closest(steps[c], *_ego_steps(batch, i)) for i, c in enumerate(command)]  # from the anchors
    assert model.last_assignment["plan_positive"].tolist() == positive
    assert model.last_assignment["timesteps"].tolist() == [3, 27]
    for layer, (cls, reg) in enumerate(zip(dp.plan_classification, dp.plan_prediction)):
        want_cls, want_reg = _plan_reference(_np(cls), _np(reg), positive, batch)
        np.testing.assert_allclose(losses[f"loss_diff_cls_{layer}"], want_cls, rtol=1e-5)
        np.testing.assert_allclose(losses[f"loss_diff_reg_{layer}"], want_reg, rtol=1e-5)
    assert len(dp.plan_classification) == 2  # both cascade layers checked
