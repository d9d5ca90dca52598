"""Sensor-free planners on hand-made batches with known answers."""
from __future__ import annotations

import math

import numpy as np
import torch

from ddeval.data.info_batches import InfoBatches, ego_history
from ddeval_plugins.baselines.planners import ConstantVelocity, EgoMLP, GTOracle


def _status(speed: float, yaw_rate: float = 0.0) -> torch.Tensor:
    s = torch.zeros(1, 10)
    s[0, 6], s[0, 5] = speed, yaw_rate
    return s


def test_constant_velocity_straight_from_can_speed():
    plan = ConstantVelocity().plan({"ego_status": _status(4.0)}).plan
    assert torch.allclose(plan[0, :, 1], torch.tensor([2.0, 4.0, 6.0, 8.0, 10.0, 12.0]))
    assert torch.all(plan[0, :, 0] == 0)


def test_constant_velocity_with_yaw_rate_follows_a_circle():
    speed, rate = 5.0, 0.2  # left turn, radius 25 m
    plan = ConstantVelocity(use_yaw_rate=True).plan({"ego_status": _status(speed, rate)}).plan[0]
    radius = speed / rate
    centre = torch.tensor([-radius, 0.0])  # left of the ego, lidar x is to the right
    assert torch.allclose((plan - centre).norm(dim=1), torch.full((6,), radius), atol=1e-4)
    assert plan[-1, 0] < -2.0  # it drifts left (negative x)
    t = 3.0
    assert math.isclose(float(plan[-1, 1]), radius * math.sin(rate * t), rel_tol=1e-5)


def test_constant_velocity_from_history():
    batch = {"ego_hist_trajs": torch.tensor([[[0.2, -4.0], [0.1, -2.0]]]), "ego_hist_masks": torch.ones(1, 2)}
    plan = ConstantVelocity(source="history").plan(batch).plan[0]
    assert torch.allclose(plan[0], torch.tensor([-0.1, 2.0])) and torch.allclose(plan[5], torch.tensor([-0.6, 12.0]))


def test_gt_oracle_repeats_the_last_valid_waypoint():
    fut = torch.arange(12, dtype=torch.float32).view(1, 6, 2)
    mask = torch.tensor([[1, 1, 1, 0, 0, 0]], dtype=torch.float32)
    plan = GTOracle().plan({"ego_fut_trajs": fut, "ego_fut_masks": mask}).plan[0]
    assert torch.equal(plan[:3], fut[0, :3]) and torch.equal(plan[3:], fut[0, 2:3].expand(3, 2))


def test_ego_mlp_learns_a_constant_velocity_world():
    torch.manual_seed(0)
    n = 256
    speed = torch.rand(n) * 10
    status = torch.zeros(n, 10)
    status[:, 6] = speed
    t = torch.arange(1, 7) * 0.5
    gt = torch.stack([torch.zeros(n, 6), speed[:, None] * t], dim=-1)
    batch = {"ego_status": status, "command": torch.full((n,), 2), "ego_fut_trajs": gt,
             "ego_fut_masks": torch.ones(n, 6), "ego_hist_trajs": torch.zeros(n, 2, 2),
             "ego_hist_masks": torch.zeros(n, 2)}
    model = EgoMLP(hidden=64, layers=3)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = float(model.loss(batch)["loss_plan_l1"].detach())
    for _ in range(300):
        opt.zero_grad()
        model.loss(batch)["loss_plan_l1"].backward()
        opt.step()
    assert float(model.loss(batch)["loss_plan_l1"].detach()) < 0.1 * first
    # the module call is the contract: losses in training mode, one Prediction with the plan in eval mode
    assert torch.equal(model.train()(batch)["loss_plan_l1"], model.loss(batch)["loss_plan_l1"])
    with torch.no_grad():
        pred = model.eval()(batch)
        assert pred.detection is None and torch.equal(pred.plan.plan, model.plan(batch).plan)


def _info(k: int, scene: str, x: float) -> dict:
    """Ego moving along global +x (ego frame = global heading 0); lidar as nuScenes (rotated -90 deg about z)."""
    q = [math.cos(-math.pi / 4), 0.0, 0.0, math.sin(-math.pi / 4)]
    return {"token": f"s{k}", "scene_token": scene, "timestamp": k, "ego2global_translation": [x, 0.0, 0.0],
            "ego2global_rotation": [1.0, 0.0, 0.0, 0.0], "lidar2ego_translation": [0.0, 0.0, 1.8],
            "lidar2ego_rotation": q, "gt_ego_fut_trajs": np.tile([0.0, 2.0], (6, 1)),
            "gt_ego_fut_masks": np.ones(6), "gt_ego_fut_cmd": np.array([0.0, 0.0, 1.0]), "ego_status": np.zeros(10)}


def test_ego_history_in_the_current_lidar_frame():
    infos = [_info(0, "a", 0.0), _info(1, "a", 2.0), _info(2, "a", 4.0), _info(3, "b", 100.0)]
    h = ego_history(infos)
    assert np.allclose(h["ego_hist_trajs"][2], [[0.0, -4.0], [0.0, -2.0]], atol=1e-9)  # behind = -y (lidar frame)
    assert h["ego_hist_masks"][2].tolist() == [1, 1] and h["ego_hist_masks"][1].tolist() == [0, 1]
    assert h["ego_hist_masks"][3].tolist() == [0, 0]  # a new scene has no history
    item = InfoBatches(infos)[1]
    assert torch.allclose(item["ego_fut_trajs"][:, 1], torch.arange(1, 7) * 2.0) and int(item["command"]) == 2
