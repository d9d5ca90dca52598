"""Instance bank: anchor projection by hand, time gating with float64 timestamps, top-k merge, decay, ids."""
from __future__ import annotations

import math

import numpy as np
import torch

from ddeval_plugins.sparse_perception import InstanceBank, project_box_anchors, project_point_anchors


def pose(yaw: float, x: float, y: float) -> torch.Tensor:
    """Lidar -> global (4, 4) float64 for a planar pose."""
    c, s = math.cos(yaw), math.sin(yaw)
    return torch.tensor([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float64)


def test_box_projection_hand_case():
    # A box at (10, 0) heading +x moving at (1, 0) m/s; between frames (0.5 s) the ego drives 2 m forward (+y)
    # and turns 90 deg left. Global position after 0.5 s: (10.5, 0); in the new frame: R(-90)((10.5, 0) - (0, 2))
    # = (-2, -10.5). Heading +x becomes -90 deg (sin -1, cos 0); velocity (1, 0) becomes (0, -1).
    anchor = torch.tensor([[[10.0, 0.0, 0.5, 1.0, 0.5, 0.2, 0.0, 1.0, 1.0, 0.0, 0.0]]])
    T_prev2cur = torch.linalg.inv(pose(math.pi / 2, 0.0, 2.0)) @ pose(0.0, 0.0, 0.0)
    out = project_box_anchors(anchor, T_prev2cur[None], torch.tensor([0.5], dtype=torch.float64))
    expected = torch.tensor([[[-2.0, -10.5, 0.5, 1.0, 0.5, 0.2, -1.0, 0.0, 0.0, -1.0, 0.0]]])
    torch.testing.assert_close(out, expected, atol=1e-6, rtol=0)


def test_point_projection_hand_case():
    T = (torch.linalg.inv(pose(math.pi / 2, 0.0, 2.0)))[None]
    out = project_point_anchors(torch.tensor([[[10.0, 0.0, 0.0, 5.0]]]), T, torch.zeros(1))
    torch.testing.assert_close(out, torch.tensor([[[-2.0, -10.0, 3.0, 0.0]]]), atol=1e-6, rtol=0)


def _bank(num_temp=2):
    anchors = np.zeros((4, 11), np.float32)
    anchors[:, 0] = [1.0, 2.0, 3.0, 4.0]
    anchors[:, 7] = 1.0
    return InstanceBank(anchors, embed_dims=3, num_temp_instances=num_temp, projector=project_box_anchors,
                        feat_grad=False)


def _frame(bank, t, T, logits, feature=None):
    f, a, cf, ca, dt = bank.get(1, torch.tensor([t], dtype=torch.float64), T[None], torch.linalg.inv(T)[None])
    feature = f + 0 if feature is None else feature
    merged_f, merged_a = bank.update(feature, a, logits)
    bank.cache(merged_f, merged_a, logits, torch.tensor([t], dtype=torch.float64), T[None])
    ids = bank.get_instance_id(logits)
    return cf, ca, dt, merged_f, merged_a, ids


def test_temporal_cycle_merge_decay_gating_and_ids():
    bank = _bank()
    t0 = 1.5e9  # epoch seconds: float32 could not resolve 0.5 s here
    logits1 = torch.tensor([[[0.0], [3.0], [-1.0], [2.0]]])
    cf, ca, dt, _, _, ids = _frame(bank, t0, pose(0, 0, 0), logits1)
    assert cf is None and float(dt) == 0.5 and ids.tolist() == [[0, 1, 2, 3]]
    # cached: instances 1 and 3 (scores sigmoid(3), sigmoid(2)); ids kept for them
    torch.testing.assert_close(bank.confidence, torch.sigmoid(torch.tensor([[3.0, 2.0]])))
    assert bank.instance_id.tolist() == [[1, 3, -1, -1]]

    logits2 = torch.tensor([[[-5.0], [-5.0], [1.0], [4.0]]])
    cf, ca, dt, mf, ma, ids = _frame(bank, t0 + 0.5, pose(0, 0, 1.0), logits2)
    assert abs(float(dt) - 0.5) < 1e-6
    torch.testing.assert_close(ca[0, :, 0:2], torch.tensor([[2.0, -1.0], [4.0, -1.0]]))  # ego moved 1 m forward
    torch.testing.assert_close(ma[0, :2], ca[0])  # cached first, then the top-2 current ones (3, then 2)
    torch.testing.assert_close(ma[0, 2:, 0], torch.tensor([4.0, 3.0]))
    assert ids.tolist() == [[1, 3, 4, 5]]
    # carried confidences decay: max(0.6 * old, new) for the first two slots
    c = torch.sigmoid(logits2[0, :, 0])
    expect = torch.stack([torch.maximum(0.6 * torch.sigmoid(torch.tensor(3.0)), c[0]),
                          torch.maximum(0.6 * torch.sigmoid(torch.tensor(2.0)), c[1]), c[2], c[3]])
    torch.testing.assert_close(bank.temp_confidence[0], expect)

    # a 3 s gap breaks the sequence: the current instances are kept, ids restart for everything
    cf, ca, dt, mf, ma, ids = _frame(bank, t0 + 3.5, pose(0, 0, 1.0), logits2)
    assert cf is not None and float(dt) == 0.5 and not bool(bank.mask[0])
    torch.testing.assert_close(ma[0, :, 0], torch.tensor([1.0, 2.0, 3.0, 4.0]))
    assert ids.tolist() == [[6, 7, 8, 9]]


def test_batch_size_change_resets_and_no_temporal_instances():
    bank = _bank()
    _frame(bank, 0.0, pose(0, 0, 0), torch.zeros(1, 4, 1))
    out = bank.get(2, torch.zeros(2, dtype=torch.float64), pose(0, 0, 0).expand(2, 4, 4), pose(0, 0, 0).expand(2, 4, 4))
    assert out[2] is None and out[0].shape == (2, 4, 3)
    bank0 = _bank(num_temp=0)
    _frame(bank0, 0.0, pose(0, 0, 0), torch.zeros(1, 4, 1))
    assert bank0.cached_feature is None
