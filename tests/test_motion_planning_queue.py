"""Instance queue of the motion planner: re-indexing by id, periods, masks, ego queue, projection, exact resume."""
import dataclasses
import math

import pytest
import torch

from ddeval.config import load_config
from ddeval.errors import InputError
from ddeval_plugins.motion_planning.instance_queue import EGO_ANCHOR, InstanceQueue, period_mask
from engine_utils import torch_threads
from test_motion_planning_model import TINY, _batch, tiny

D = 4


def _queue(length=4):
    torch.manual_seed(0)
    return InstanceQueue(D, length, 0.2, feature_map_scale=(2, 2)).eval()


def _pose(x):
    """lidar -> global: a pure translation by x metres along global x."""
    T = torch.eye(4, dtype=torch.float64)[None]
    T[0, 0, 3] = x
    return T


def _frame(q, ids, feat, anchor, pose_x, mask, conf, status_v=0.0):
    T = _pose(pose_x)
    out = q.get(feat, anchor, torch.tensor([ids]), torch.randn(1, D, 2, 2), torch.linalg.inv(T), mask)
    status = torch.zeros(1, 1, 10)
    status[..., 6] = status_v
    q.cache(torch.tensor([conf]), torch.tensor([ids]), T, out.ego_feature + 1.0, status)
    return out


def _anchors(xs):
    a = torch.zeros(1, len(xs), 11)
    a[0, :, 0] = torch.tensor(xs)
    a[0, :, 7] = 1.0
    return a


def test_three_frames_reindex_periods_masks():
    q = _queue()
    f1 = torch.arange(12.0).reshape(1, 3, D)
    true = torch.tensor([True])
    o1 = _frame(q, [0, 1, 2], f1, _anchors([10, 20, 30]), 0.0, None, [0.9, 0.1, 0.5], status_v=3.0)
    assert o1.temp_feature.shape == (1, 4, 1, D) and not o1.temp_mask.any()
    assert q.period.tolist() == [[1, 1, 1]] and q.ego_period.tolist() == [[1]]
    assert o1.ego_anchor[0, 0, 9] == 0.0  # no previous status yet
    # frame 2: id 2 moved to slot 0, id 0 to slot 1, a new id 5; the ego moved 1 m along global x
    f2 = 100 + torch.arange(12.0).reshape(1, 3, D)
    o2 = _frame(q, [2, 0, 5], f2, _anchors([1, 2, 3]), 1.0, true, [0.15, 0.8, 0.6])
    assert q.period.tolist() == [[2, 2, 1]] and q.ego_period.tolist() == [[2]]
    assert torch.equal(o2.temp_feature[0, 0, 0], f1[0, 2]) and torch.equal(o2.temp_feature[0, 1, 0], f1[0, 0])
    assert torch.equal(o2.temp_feature[0, 2, 0], torch.zeros(D))
    assert torch.equal(o2.temp_feature[0, :3, 1], f2[0])
    assert o2.temp_anchor[0, 0, 0, 0].item() == 30 - 1 and o2.temp_anchor[0, 1, 0, 0].item() == 10 - 1
    assert o2.temp_mask[0, :3].tolist() == [[False, False], [False, False], [True, False]]
    assert math.isclose(o2.ego_anchor[0, 0, 9].item(), 3.0)  # VY = previous predicted speed
    # the queued ego feature of frame 1 is the refined one (+1), its anchor moved by -1 m
    assert torch.allclose(o2.temp_feature[0, 3, 0], o1.ego_feature[0, 0] + 1.0)
    assert math.isclose(o2.temp_anchor[0, 3, 0, 0].item(), EGO_ANCHOR[0] - 1.0, abs_tol=1e-6)
    # frame 3: id 2 was below the 0.2 tracking threshold, so its track restarts
    o3 = _frame(q, [2, 0, 5], f2 + 100, _anchors([1, 2, 3]), 1.0, true, [0.5, 0.5, 0.5])
    assert q.period.tolist() == [[1, 3, 2]] and q.ego_period.tolist() == [[3]]
    assert o3.temp_mask[0].tolist() == [[True, True, False], [False, False, False], [True, False, False],
                                       [False, False, False]]
    assert torch.equal(o3.temp_feature[0, 0, :2], torch.zeros(2, D))
    assert torch.equal(o3.temp_feature[0, 1, 0], f1[0, 0]) and torch.equal(o3.temp_feature[0, 2, 1], f2[0, 2])


def test_length_cap_sequence_break_and_reset():
    q = _queue(length=2)
    f = torch.ones(1, 2, D)
    true, false = torch.tensor([True]), torch.tensor([False])
    for _ in range(3):
        o = _frame(q, [0, 1], f, _anchors([0, 0]), 0.0, true, [0.9, 0.9], status_v=2.0)
    assert len(q.anchor_queue) == 2 and q.period.tolist() == [[2, 2]] and o.temp_feature.shape[2] == 2
    o = _frame(q, [0, 1], f, _anchors([0, 0]), 0.0, false, [0.9, 0.9])
    assert q.ego_period.tolist() == [[1]] and o.ego_anchor[0, 0, 9] == 0.0 and o.temp_mask[0, 2].tolist() == [True,
                                                                                                             False]
    q.reset()
    assert q.period is None and q.anchor_queue == [] and q.prev_ego_status is None


def test_period_mask_values():
    m = period_mask(torch.tensor([[0, 1, 2, 4]]), 4)
    assert m[0].tolist() == [[True] * 4, [True, True, True, False], [True, True, False, False], [False] * 4]


def test_state_dict_resume_is_exact():
    q = _queue()
    for k in range(2):
        _frame(q, [0, 1, 2], torch.randn(1, 3, D), _anchors([1, 2, 3]), float(k), torch.tensor([True]),
               [0.9, 0.9, 0.9], status_v=1.5)
    r = InstanceQueue(D, 4, 0.2, feature_map_scale=(2, 2)).eval()
    r.load_state_dict(q.state_dict())
    torch.manual_seed(1)
    a = _frame(q, [1, 2, 7], torch.randn(1, 3, D), _anchors([4, 5, 6]), 2.0, torch.tensor([True]), [0.5] * 3)
    torch.manual_seed(1)
    b = _frame(r, [1, 2, 7], torch.randn(1, 3, D), _anchors([4, 5, 6]), 2.0, torch.tensor([True]), [0.5] * 3)
    for x, y in zip((a.temp_feature, a.temp_anchor, a.temp_mask, a.ego_anchor), (b.temp_feature, b.temp_anchor,
                                                                                   b.temp_mask, b.ego_anchor)):
        assert torch.equal(x, y)


def test_can_bus_ego_anchor_speed_reads_this_frames_status():
    """ego_anchor_speed="can_bus": VY = this frame's CAN-bus speed (status index 6) from the first frame on and
    across a sequence break, whatever the previous prediction; without the field, one clear error."""
    torch.manual_seed(0)
    q = InstanceQueue(D, 4, 0.2, feature_map_scale=(2, 2), ego_anchor_speed="can_bus").eval()
    status = torch.zeros(1, 10)
    f, a, T = torch.ones(1, 2, D), _anchors([0, 0]), _pose(0.0)
    for mask, speed in ((None, 4.5), (torch.tensor([True]), 6.25), (torch.tensor([False]), 1.5)):
        status[0, 6] = speed
        out = q.get(f, a, torch.tensor([[0, 1]]), torch.randn(1, D, 2, 2), torch.linalg.inv(T), mask, status)
        assert out.ego_anchor[0, 0, 9].item() == speed
        assert torch.equal(out.ego_anchor[0, 0, :9], torch.tensor(EGO_ANCHOR[:9]))
        q.cache(torch.tensor([[0.9, 0.9]]), torch.tensor([[0, 1]]), T, out.ego_feature, torch.full((1, 1, 10), 9.0))
    with pytest.raises(InputError, match="ego_status"):
        q.get(f, a, torch.tensor([[0, 1]]), torch.randn(1, D, 2, 2), torch.linalg.inv(T), None)
    with pytest.raises(InputError, match="ego_anchor_speed"):
        InstanceQueue(D, ego_anchor_speed="gps")


def test_can_bus_config_declares_the_ego_status_input():
    exp = load_config("configs/tiny_stage2_sparsedrive_ego.py")
    assert exp.model.ego_anchor_speed == "can_bus" and exp.model.validate() == []
    bad = dataclasses.replace(exp.model, ego_anchor_speed="gps").validate()
    assert any(p.startswith("ego_anchor_speed: expected one of ['predicted', 'can_bus']") for p in bad)
    model = dataclasses.replace(load_config("configs/tiny_stage2.py").model, ego_anchor_speed="can_bus").build()
    assert model.inputs.ego_status and model.inputs.camera and model.inputs.command
    assert not load_config("configs/tiny_stage2.py").model.build().inputs.ego_status


def test_ego_status_embed_adds_the_encoded_status_to_the_ego_query():
    """ego_status_embed=True: the ego query = the CAM_FRONT encoding + ego_status_encoder(status), recomputed here
    from the two modules; the reference queue has no such module; a missing, mis-shaped or non-finite status is one
    clear error."""
    assert InstanceQueue(D).ego_status_encoder is None and not InstanceQueue(D).reads_ego_status
    torch.manual_seed(0)
    q = InstanceQueue(D, 4, 0.2, feature_map_scale=(2, 2), ego_status_embed=True).eval()
    assert q.reads_ego_status and q.ego_anchor_speed == "predicted"
    fmap, f, a = torch.randn(1, D, 2, 2), torch.ones(1, 2, D), _anchors([0, 0])
    ids, T_inv = torch.tensor([[0, 1]]), torch.linalg.inv(_pose(0.0))
    slow, fast = torch.zeros(1, 10), torch.zeros(1, 10)
    slow[0, 6], fast[0, 6] = 1.0, 12.0
    outs = []
    for status in (slow, fast):
        q.reset()
        out = q.get(f, a, ids, fmap, T_inv, None, status)
        expected = q.ego_feature(fmap) + q.ego_status_encoder(status)[:, None]
        assert torch.allclose(out.ego_feature, expected) and torch.equal(q.ego_feature_queue[-1], out.ego_feature)
        assert out.ego_anchor[0, 0, 9].item() == 0.0  # the anchor's VY still follows ego_anchor_speed
        outs.append(out.ego_feature)
    assert not torch.allclose(outs[0], outs[1])
    for bad, found in ((None, "none"), (torch.zeros(1, 9), r"shape \(1, 9\)"),
                       (torch.full((1, 10), float("nan")), "NaN")):
        with pytest.raises(InputError, match=found):
            q.get(f, a, ids, fmap, T_inv, None, bad)


def test_ego_status_embed_config_declares_the_input_and_trains_the_encoder():
    with torch_threads(1):
        torch.manual_seed(0)
        model = tiny(TINY, "model.ego_status_embed=true").model.build().train()
        losses = model(_batch())
        sum(losses.values()).backward()
    assert model.inputs.ego_status and model.inputs.camera
    names = [n for n, _ in model.named_parameters() if "ego_status_encoder" in n]
    assert names and all(n.startswith("motion_plan_head.instance_queue.ego_status_encoder.") for n in names)
    encoder = model.motion_plan_head.instance_queue.ego_status_encoder
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in encoder.parameters())
    plain = tiny().model.build()
    assert not any("ego_status_encoder" in n for n in plain.state_dict())
