"""Motion planner head: mode queries, anchors, op order, output shapes, and the reference checkpoint's keys."""
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from ddeval.errors import InputError
from ddeval_plugins.motion_planning.head import build_motion_plan_head
from ddeval_plugins.motion_planning.layers import build_motion_layers, motion_operation_order
from ddeval_plugins.motion_planning.mode_queries import (agent_to_lidar, check_anchor_shape, init_motion_anchors,
                                                          init_plan_anchors, sine_embedding)
from ddeval_plugins.sparse_perception.anchor_blocks import BoxAnchorEncoder
from ddeval_plugins.sparse_perception.head import HeadOutput

MANIFEST = Path(__file__).parent / "data" / "reference_checkpoints" / "sparsedrive_small_stage2.json"
D, A, M, C = 32, 7, 5, 3


def test_sine_embedding_known_values():
    e = sine_embedding(torch.tensor([[0.25, 0.5]]), 8)
    # y first: a_0 = 2 pi 0.5 = pi, a_1 = pi, a_2 = a_3 = pi / 10000^(2/4) = pi / 100
    y = [math.sin(math.pi), math.cos(math.pi), math.sin(math.pi / 100), math.cos(math.pi / 100)]
    x = [math.sin(math.pi / 2), math.cos(math.pi / 2), math.sin(math.pi / 200), math.cos(math.pi / 200)]
    assert torch.allclose(e[0], torch.tensor(y + x), atol=1e-6)


def test_agent_to_lidar_rotates_by_yaw():
    box = torch.zeros(1, 1, 11)
    box[..., 6], box[..., 7] = 2.0, 0.0  # raw sin / cos, yaw = +90 deg
    out = agent_to_lidar(torch.tensor([1.0, 0.0]).expand(1, 1, 1, 1, 2), box)
    assert torch.allclose(out.flatten(), torch.tensor([0.0, 1.0]), atol=1e-6)


def test_anchor_shape_check_and_generated_anchors():
    with pytest.raises(InputError, match=r"expected shape \(10, 6, 12, 2\), found shape \(6, 12, 2\)"):
        check_anchor_shape(np.zeros((6, 12, 2)), (10, 6, 12, 2), "motion anchors")
    plan = init_plan_anchors(6, 6)
    assert plan.shape == (3, 6, 6, 2) and (plan[0, :, -1, 0] > 0).all() and (plan[1, :, -1, 0] < 0).all()
    assert np.allclose(plan[2, :, :, 0], 0) and (plan[..., -1, 1] > 0).all()
    assert init_motion_anchors(10, 6, 12).shape == (10, 6, 12, 2)


def test_operation_order_is_validated():
    with pytest.raises(InputError, match=r"operation_order\[1\]: expected one of temp_gnn"):
        build_motion_layers(["temp_gnn", "deformable", "refine"], embed_dims=D, num_heads=4)
    assert motion_operation_order(1) == ["temp_gnn", "gnn", "norm", "cross_gnn", "norm", "ffn", "norm", "refine"]


def _inputs(b=2):
    det = HeadOutput(classification=[torch.randn(b, A, C)], prediction=[torch.randn(b, A, 11)],
                     instance_feature=torch.randn(b, A, D), anchor_embed=torch.randn(b, A, D),
                     instance_id=torch.arange(A).repeat(b, 1))
    mp = HeadOutput(classification=[torch.randn(b, 4, 3)], prediction=[torch.randn(b, 4, 40)],
                    instance_feature=torch.randn(b, 4, D), anchor_embed=torch.randn(b, 4, D))
    fmap = [torch.randn(b, 6, D, 4, 8)]
    T = torch.eye(4, dtype=torch.float64).repeat(b, 1, 1)
    return det, mp, fmap, {"T_global": T, "T_global_inv": T}


def test_forward_shapes_and_queue_growth():
    torch.manual_seed(0)
    head = build_motion_plan_head(init_motion_anchors(C, M, 4), init_plan_anchors(2, 3), D, num_heads=4,
                                  num_layers=1, feature_map_scale=(4, 8), num_det=3, num_map=2).eval()
    enc = BoxAnchorEncoder((8, 8, 8, 8))
    for frame in range(2):
        out = head(*_inputs(), enc, torch.tensor([True, False]) if frame else None)
    assert out.motion_classification[-1].shape == (2, A, M)
    assert out.motion_prediction[-1].shape == (2, A, M, 4, 2)
    assert out.plan_classification[-1].shape == (2, 1, 6) and out.plan_prediction[-1].shape == (2, 1, 6, 3, 2)
    assert out.plan_status[-1].shape == (2, 1, 10)
    assert out.period.tolist() == [[2] * A] * 2 and out.ego_period.tolist() == [[2], [1]]
    assert torch.isfinite(out.plan_prediction[-1]).all()


def test_reference_size_head_matches_the_checkpoint_manifest():
    ref = json.loads(MANIFEST.read_text())
    prefix = "head.motion_plan_head."
    want = {k[len(prefix):]: tuple(v) for part in ("params", "buffers") for k, v in ref[part].items()
            if k.startswith(prefix)}
    head = build_motion_plan_head(np.zeros((10, 6, 12, 2)), np.zeros((3, 6, 6, 2)))
    have = {k: tuple(v.shape) for k, v in head.state_dict().items() if not k.endswith("_extra_state")}
    matched = sum(have.get(k) == s for k, s in want.items())
    assert (matched, len(want)) == (len(want), 145) and set(have) == set(want)
    frozen = {k for k, p in head.named_parameters() if not p.requires_grad}
    assert frozen == {"motion_anchor", "plan_anchor", "instance_queue.ego_anchor"}
    n = sum(p.numel() for p in head.parameters())
    assert n == ref["by_top_module"]["head.motion_plan_head"]
