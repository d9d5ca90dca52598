"""Planning / motion decoding: headings, the corner collision test (against shapely), rescoring, the ego-shift bug."""
import math

import numpy as np
import torch
from shapely.geometry import Point, Polygon

from ddeval_plugins.motion_planning.decode import (bev_corners, check_collision, decode_motion, decode_planning,
                                                   rescore, shift_ego_boxes, trajectory_yaw)


def test_trajectory_yaw_cases():
    along_x = torch.tensor([[0.0, 0.0], [1.0, 0.0], [2.0, 1.0]])
    assert torch.allclose(trajectory_yaw(along_x, math.pi / 2), torch.tensor([math.pi / 2, math.atan2(1, 2),
                                                                            math.atan2(1, 1)]))
    static = torch.tensor([[0.0, 0.0], [0.1, 0.0], [0.2, 0.2]])
    assert torch.allclose(trajectory_yaw(static, 0.3), torch.full((3,), 0.3))


def test_corner_test_hand_cases():
    b1 = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.0, 0.0]] * 2)
    b2 = torch.tensor([[2.5, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0], [3.1, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0]])
    assert check_collision(b1, b2).tolist() == [True, False]
    # a plus-shaped crossing has no corner inside either box: the rough test says no collision, as the reference
    cross = torch.tensor([[0.0, 0.0, 0.0, 6.0, 1.0, 1.0, math.pi / 2]])
    assert not check_collision(b1[:1], cross).item()


def _shapely_corner_collision(a, b):
    pa, pb = Polygon(bev_corners(a[None])[0].tolist()), Polygon(bev_corners(b[None])[0].tolist())
    ca, cb = bev_corners(a[None])[0].tolist(), bev_corners(b[None])[0].tolist()
    return any(pb.covers(Point(p)) for p in ca) or any(pa.covers(Point(p)) for p in cb)


def test_collision_matches_an_independent_shapely_check():
    g = torch.Generator().manual_seed(0)
    n = 400
    boxes = torch.zeros(2, n, 7, dtype=torch.float64)
    boxes[..., :2] = torch.rand(2, n, 2, generator=g, dtype=torch.float64) * 8 - 4
    boxes[..., 3:5] = torch.rand(2, n, 2, generator=g, dtype=torch.float64) * 4 + 0.3
    boxes[..., 6] = torch.rand(2, n, generator=g, dtype=torch.float64) * 2 * math.pi - math.pi
    got = check_collision(boxes[0], boxes[1]).tolist()
    want = [_shapely_corner_collision(boxes[0, i], boxes[1, i]) for i in range(n)]
    assert got == want and 50 < sum(want) < n - 50


def _scene(agent_y, conf_logit=10.0, k=2, t=6):
    """Ego mode 0 creeps forward (static, heading +y), mode 1 drives to (-20, pi); one 1 x 1 agent at (0, agent_y).

    Mode 1's y = pi keeps the reference bug's corruption of the first two flat boxes (mode 0, steps 1 and 2) away
    from the agent: y0 += 0.5 cos(pi) moves box 0 back, y1 += 0.5 sin(pi) leaves box 1."""
    plan = torch.zeros(1, k, t, 2)
    plan[0, 0, :, 1] = 0.05 * torch.arange(1, t + 1)
    plan[0, 1, :, 0], plan[0, 1, :, 1] = -20.0, math.pi
    det = torch.zeros(1, 1, 11)
    det[0, 0, 1], det[0, 0, 7] = agent_y, 1.0  # log sizes 0 -> 1 m, yaw 0
    return plan, torch.zeros(1, 1, 2), torch.zeros(1, 1, 2, 12, 2), det, torch.sigmoid(torch.tensor([[conf_logit]]))


def test_rescore_penalises_colliding_modes_only():
    plan, mcls, mreg, det, conf = _scene(agent_y=2.0)
    cls = torch.tensor([[1.0, 0.0]])
    assert rescore(cls, plan, mcls, mreg, det, conf).tolist() == [[1.0 - 999.0, 0.0]]
    plan_all = plan.clone()
    plan_all[0, 1] = plan[0, 0]
    assert rescore(cls, plan_all, mcls, mreg, det, conf).tolist() == [[1.0, 0.0]]  # all collide: none penalised
    plan, mcls, mreg, det, conf = _scene(agent_y=2.0, conf_logit=-1.0)  # below 0.5 confidence: ignored
    assert rescore(cls, plan, mcls, mreg, det, conf).tolist() == [[1.0, 0.0]]


def test_reference_ego_shift_bug_is_reproduced_and_switchable():
    # ego mode 0's front reaches y = 0.3 + 2.244; the agent's rear is at 2.6: only a 0.5 m forward shift collides
    plan, mcls, mreg, det, conf = _scene(agent_y=3.1)
    cls = torch.tensor([[1.0, 0.0]])
    assert rescore(cls, plan, mcls, mreg, det, conf, reference_bug=True).tolist() == [[1.0, 0.0]]
    assert rescore(cls, plan, mcls, mreg, det, conf, reference_bug=False).tolist() == [[1.0 - 999.0, 0.0]]
    # with mode 1 at y = 0 the bug's corruption alone moves box 0 (mode 0, step 1) 0.5 m forward: a collision
    plan[0, 1, :, 1] = 0.0
    assert rescore(cls, plan, mcls, mreg, det, conf, reference_bug=True).tolist() == [[1.0 - 999.0, 0.0]]
    flat = torch.rand(9, 7, dtype=torch.float64)
    bug = shift_ego_boxes(flat, True)
    assert torch.equal(bug[2:], flat[2:]) and torch.allclose(bug[0], flat[0] + 0.5 * flat[6].cos())
    assert torch.allclose(bug[1], flat[1] + 0.5 * flat[6].sin())
    fixed = shift_ego_boxes(flat, False)
    assert torch.allclose(fixed[:, 0], flat[:, 0] + 0.5 * flat[:, 6].cos()) and torch.equal(fixed[:, 2:], flat[:, 2:])


def test_decode_planning_selects_the_command_row():
    k, t = 2, 3
    reg = torch.zeros(1, 1, 3 * k, t, 2)
    reg[0, 0, 2 * k + 1, :, 1] = 1.0  # straight (command 2), mode 1: 1 m per step forward
    cls = torch.zeros(1, 1, 3 * k)
    cls[0, 0, 0], cls[0, 0, 2 * k + 1] = 5.0, 1.0  # the best logit overall belongs to command 0
    out = decode_planning(cls, reg, torch.tensor([2]), torch.zeros(1, 1, 2), torch.zeros(1, 1, 2, 12, 2),
                          torch.zeros(1, 1, 11), torch.full((1, 1, 3), -10.0), use_rescore=True)
    assert out["mode"].tolist() == [1] and out["plan"][0, :, 1].tolist() == [1.0, 2.0, 3.0]
    assert out["candidates"].shape == (1, k, t, 2) and out["all_scores"].shape == (1, 3, k)
    assert math.isclose(out["scores"][0, 1].item(), 1 / (1 + math.exp(-1)), rel_tol=1e-6)


def test_decode_motion_is_cumsum_plus_centre():
    reg = torch.zeros(1, 3, 2, 4, 2)
    reg[0, 2, 1, :, 0] = 1.0
    det = [{"indices": torch.tensor([2]), "boxes_3d": torch.tensor([[5.0, 6.0] + [0.0] * 8])}]
    out = decode_motion(torch.zeros(1, 3, 2), reg, det)
    assert out[0]["trajectories"].shape == (1, 2, 4, 2) and out[0]["probabilities"].tolist() == [[0.5, 0.5]]
    assert np.allclose(out[0]["trajectories"][0, 1].numpy(), [[6, 6], [7, 6], [8, 6], [9, 6]])
    assert np.allclose(out[0]["trajectories"][0, 0].numpy(), [[5, 6]] * 4)


def test_the_command_rows_scores_are_those_of_all_scores_bit_for_bit():
    """`scores` is the command row of `all_scores` exactly: one sigmoid over every row. With a separate sigmoid of
    the (B, K) row (before 2026-12-24) one number of the last bit differed here for K = 3 and for K = 17, and 3 of
    a tiny stage-2 model's 60 scores in a `ddeval test` file (torch's CPU sigmoid of one value can change in the
    last bit with the length of the tensor it is computed in)."""
    g = torch.Generator().manual_seed(0)
    for k in (1, 2, 3, 5, 6, 7, 8, 9, 17, 20):
        cls = torch.randn(4, 1, 3 * k, generator=g) * 4
        reg = torch.randn(4, 1, 3 * k, 6, 2, generator=g)
        command = torch.tensor([0, 1, 2, 2])
        out = decode_planning(cls, reg, command, torch.zeros(4, 1, 2), torch.zeros(4, 1, 2, 12, 2),
                              torch.zeros(4, 1, 11), torch.full((4, 1, 3), -10.0), use_rescore=True)
        rows = torch.arange(4)
        assert torch.equal(out["scores"], out["all_scores"][rows, command]), k
        assert torch.equal(out["candidates"], out["all_candidates"][rows, command]), k
