"""AdamW parameter groups, the warm-up + cosine schedule at known iterations, clipping, lr scaling, batch split."""
from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from ddeval.engine import distributed as D
from ddeval.engine.optim import Schedule, WarmupCosineLR, build_optimizer, clip_gradients, param_groups
from ddeval.errors import InputError


class _Net(nn.Module):
    def __init__(self, prefixes=None):
        super().__init__()
        self.backbone = nn.Linear(2, 3)
        self.encoder = nn.Linear(3, 3)
        self.head = nn.Linear(3, 1)
        self.frozen = nn.Linear(1, 1)
        self.frozen.requires_grad_(False)
        if prefixes is not None:
            self.backbone_prefixes = prefixes


def test_groups_split_backbone_and_drop_frozen():
    groups = {g["name"]: g for g in param_groups(_Net(), weight_decay=1e-3, backbone_lr_mult=0.5)}
    assert groups["backbone"]["param_names"] == ["backbone.weight", "backbone.bias"]
    assert groups["backbone"]["lr_mult"] == 0.5
    assert groups["default"]["param_names"] == ["encoder.weight", "encoder.bias", "head.weight", "head.bias"]
    assert groups["default"]["lr_mult"] == 1.0
    assert all(g["weight_decay"] == 1e-3 for g in groups.values())  # decay on all parameters (SparseDrive)


def test_model_declares_its_backbone():
    groups = {g["name"]: g for g in param_groups(_Net(prefixes=("encoder.",)), 0.0, 0.1)}
    assert groups["backbone"]["param_names"] == ["encoder.weight", "encoder.bias"]
    assert "backbone.weight" in groups["default"]["param_names"]


def test_schedule_values_at_known_iterations():
    s = Schedule(total=100, warmup_iters=10, warmup_ratio=1 / 3, min_lr_ratio=1e-3)
    # it 0: cosine 1, warm-up factor 1 - (1 - 0) * 2/3 = 1/3
    assert s.factor(0) == pytest.approx(1 / 3, rel=1e-12)
    # it 5: cos(9 deg) = 0.98768834 -> (1 + c) / 2 = 0.99384417 -> 0.001 + 0.999 * that = 0.99385033; x (1 - 0.5 * 2/3)
    assert s.factor(5) == pytest.approx(0.99385033 * 2 / 3, rel=1e-7)
    # it 10: warm-up over; cos(18 deg) = 0.95105652 -> 0.001 + 0.999 * 0.97552826 = 0.97555273
    assert s.factor(10) == pytest.approx(0.97555273, rel=1e-7)
    assert s.factor(50) == pytest.approx(0.001 + 0.999 * 0.5, rel=1e-12)
    assert s.factor(100) == pytest.approx(1e-3, rel=1e-9)


def test_sparsedrive_stage1_recipe_lr():
    # lr 4e-4, 500 warm-up iterations from lr/3, cosine over 43,900 to 1e-3 * lr (spec/model.md §1.6)
    s = Schedule(total=43900, warmup_iters=500, warmup_ratio=1 / 3, min_lr_ratio=1e-3)
    cos_250 = 1e-3 + 0.999 * (1 + math.cos(math.pi * 250 / 43900)) / 2
    assert 4e-4 * s.factor(250) == pytest.approx(4e-4 * cos_250 * (2 / 3), rel=1e-12)
    assert 4e-4 * s.factor(500) == pytest.approx(4e-4 * (1e-3 + 0.999 * (1 + math.cos(math.pi * 500 / 43900)) / 2))


def test_scheduler_sets_group_lrs_with_multiplier():
    net = _Net()
    opt = build_optimizer(net, lr=1e-3, weight_decay=0.0, backbone_lr_mult=0.5)
    sched = WarmupCosineLR(opt, 1e-3, Schedule(total=100, warmup_iters=0, min_lr_ratio=1e-3))
    lrs = sched.apply(50)
    assert lrs == pytest.approx([0.5 * 1e-3 * 0.5005, 1e-3 * 0.5005])
    state = sched.state_dict()
    other = WarmupCosineLR(opt, 9.0, Schedule(total=1))
    other.load_state_dict(state)
    assert other.apply(50) == pytest.approx(lrs) and other.last_iter == 50


def test_clip_gradients_returns_norm_before_clipping():
    p = nn.Parameter(torch.zeros(2))
    p.grad = torch.tensor([3.0, 4.0])
    assert float(clip_gradients([p], 0.0)) == pytest.approx(5.0)
    assert p.grad.tolist() == [3.0, 4.0]
    assert float(clip_gradients([p], 1.0)) == pytest.approx(5.0)
    assert p.grad.tolist() == pytest.approx([0.6, 0.8], rel=1e-5)
    q = nn.Parameter(torch.zeros(1))
    q.grad = torch.tensor([float("nan")])
    assert not math.isfinite(float(clip_gradients([p, q], 1.0)))


def test_lr_scaling_and_batch_split():
    assert D.scaled_lr(1e-3, global_batch=64, base_batch=32, enabled=True) == pytest.approx(2e-3)
    assert D.scaled_lr(1e-3, global_batch=64, base_batch=32, enabled=False) == 1e-3
    assert D.local_batch_size(8, 2) == 4
    with pytest.raises(InputError, match="multiple of the 3 processes"):
        D.local_batch_size(8, 3)
