"""Motion / planning targets and losses on hand-computed cases (weights 0.2 / 0.2 and 0.5 / 1 / 1)."""
import math

import torch

from ddeval_plugins.motion_planning.losses import (absolute_to_steps, best_mode, motion_loss, motion_targets,
                                                   planning_loss)

FOCAL_AT_ZERO_LOGITS = 0.25 * math.log(2)  # one row of 2 zero logits with one positive: ln2 (0.25/4 + 0.75/4)


def test_absolute_to_steps_and_best_mode():
    steps = absolute_to_steps(torch.tensor([[0.0, 1.0], [0.0, 3.0], [1.0, 3.0]]))
    assert steps.tolist() == [[0, 1], [0, 2], [1, 0]]
    pred = torch.tensor([[[0.0, 1.0], [0.0, 9.0]], [[0.0, 0.0], [0.0, 2.0]]])  # 2 modes x 2 steps
    target = torch.tensor([[0.0, 1.0], [0.0, 2.0]])
    assert best_mode(pred, target, torch.tensor([1.0, 1.0])).item() == 1
    assert best_mode(pred, target, torch.tensor([1.0, 0.0])).item() == 0  # the bad second step is masked


def test_motion_targets_follow_the_det_indices():
    reg = torch.zeros(2, 3, 2, 2, 2)
    gt = [torch.tensor([[[1.0, 0.0], [1.0, 0.0]], [[2.0, 0.0], [2.0, 0.0]]]), torch.zeros(0, 2, 2)]
    masks = [torch.tensor([[1.0, 1.0], [1.0, 0.0]]), torch.zeros(0, 2)]
    idx = [(torch.tensor([2, 0]), torch.tensor([0, 1])), None]
    target, weight, n = motion_targets(reg, idx, gt, masks)
    assert n == 2 and torch.equal(target[0, 2], gt[0][0]) and torch.equal(target[0, 0], gt[0][1])
    assert weight[0].tolist() == [[1, 0], [0, 0], [1, 1]] and not weight[1].any()


def test_motion_loss_hand_computed():
    reg = torch.zeros(1, 2, 2, 2, 2)
    reg[0, 1, 1] = torch.tensor([[1.5, 0.0], [1.0, 0.0]])  # matched detection, mode 1: 0.5 m off at step 0
    target = torch.zeros(1, 2, 2, 2)
    target[0, 1] = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    weight = torch.tensor([[[0.0, 0.0], [1.0, 1.0]]])
    out, mode = motion_loss(torch.zeros(1, 2, 2), reg, target, weight, 1)
    assert math.isclose(out["cls"].item(), FOCAL_AT_ZERO_LOGITS * 0.2, rel_tol=1e-5)
    assert math.isclose(out["reg"].item(), (0.5 + 0.5) * 0.2, rel_tol=1e-5)  # cumulative: both steps 0.5 off
    assert mode.tolist() == [[-1, 1]]  # the unmatched slot has no positive
    assert motion_loss(torch.zeros(1, 2, 2), reg, target, weight, 4)[0]["reg"].item() < out["reg"].item()


def test_planning_loss_uses_the_command_row_and_masks():
    k, t = 2, 2
    reg = torch.full((1, 1, 3 * k, t, 2), 50.0)  # other commands: far off, must not matter
    reg[0, 0, 1 * k + 0] = torch.tensor([[0.2, 1.0], [5.0, 5.0]])  # command 1, mode 0 (second step masked)
    reg[0, 0, 1 * k + 1] = torch.tensor([[0.0, 0.0], [0.0, 0.0]])
    gt = torch.tensor([[[0.0, 1.0], [0.0, 3.0]]])
    status = torch.zeros(1, 1, 10)
    out, mode = planning_loss(torch.zeros(1, 1, 3 * k), reg, status, gt, torch.tensor([[1.0, 0.0]]),
                              torch.tensor([1]), torch.ones(1, 10))
    assert mode.tolist() == [0]  # the masked second step does not count
    assert math.isclose(out["cls"].item(), FOCAL_AT_ZERO_LOGITS / 2 * 0.5, rel_tol=1e-5)  # mean over B K = 2
    assert math.isclose(out["reg"].item(), 0.2 / (t * 2), rel_tol=1e-5)
    assert math.isclose(out["status"].item(), 1.0)
    empty, _ = planning_loss(torch.zeros(1, 1, 3 * k), reg, status, gt, torch.zeros(1, 2), torch.tensor([1]),
                             torch.zeros(1, 10))
    assert empty["cls"].item() == 0 and empty["reg"].item() == 0
