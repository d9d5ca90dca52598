"""Deformable feature aggregation against a by-hand loop implementation, and the key-point generators."""
from __future__ import annotations

import math

import torch

from ddeval_plugins.sparse_perception import (BoxKeyPointsGenerator, DeformableFeatureAggregation,
                                              PointKeyPointsGenerator, aggregate, project_points)


def bilinear_by_hand(fmap: torch.Tensor, u: float, v: float) -> torch.Tensor:
    """fmap (C, H, W); pixel centres at (i + 0.5) / size; corners outside read 0."""
    c, h, w = fmap.shape
    x, y = u * w - 0.5, v * h - 0.5
    x0, y0 = math.floor(x), math.floor(y)
    out = torch.zeros(c, dtype=fmap.dtype)
    for yy, wy in ((y0, 1 - (y - y0)), (y0 + 1, y - y0)):
        for xx, wx in ((x0, 1 - (x - x0)), (x0 + 1, x - x0)):
            if 0 <= yy < h and 0 <= xx < w:
                out += wy * wx * fmap[:, yy, xx]
    return out


def aggregate_by_hand(feature_maps, key_points, proj, image_wh, weights):
    """Loops over batch, anchor, camera, level, point; projection and validity written out per point."""
    b, a, k, _ = key_points.shape
    n, lv, g = proj.shape[1], len(feature_maps), weights.shape[-1]
    c = feature_maps[0].shape[2]
    out = torch.zeros(b, a, c, dtype=key_points.dtype)
    for bi in range(b):
        for ai in range(a):
            for ni in range(n):
                for ki in range(k):
                    p = proj[bi, ni] @ torch.cat([key_points[bi, ai, ki], torch.ones(1, dtype=key_points.dtype)])
                    depth = max(float(p[2]), 1e-5)
                    u = float(p[0]) / depth / float(image_wh[bi, ni, 0])
                    v = float(p[1]) / depth / float(image_wh[bi, ni, 1])
                    if not (0 < u < 1 and 0 < v < 1):
                        continue
                    for li in range(lv):
                        s = bilinear_by_hand(feature_maps[li][bi, ni], u, v)
                        for gi in range(g):
                            sl = slice(gi * c // g, (gi + 1) * c // g)
                            out[bi, ai, sl] += weights[bi, ai, ni, li, ki, gi] * s[sl]
    return out


def _camera_setup(b=1, n=2, dtype=torch.float64):
    """Pinhole cameras looking along +y (forward) and -y of the lidar frame, 64 x 32 images."""
    K = torch.tensor([[30.0, 0, 32, 0], [0, 30.0, 16, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=dtype)
    # camera frame: x right, y down, z forward; lidar: x right, y forward, z up
    front = torch.tensor([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=dtype)
    back = torch.tensor([[-1.0, 0, 0, 0], [0, 0, -1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], dtype=dtype)
    proj = torch.stack([K @ front, K @ back][:n])[None].expand(b, -1, -1, -1).clone()
    wh = torch.tensor([64.0, 32.0], dtype=dtype).expand(b, n, 2).clone()
    return proj, wh


def test_aggregate_matches_loops():
    g = torch.Generator().manual_seed(0)
    b, n, a, k, c, grp = 2, 2, 3, 5, 4, 2
    proj, wh = _camera_setup(b, n)
    key_points = torch.randn(b, a, k, 3, generator=g, dtype=torch.float64) * torch.tensor([6.0, 8.0, 1.0],
                                                                                            dtype=torch.float64)
    key_points[0, 0, 0] = torch.tensor([0.0, 0.0, 0.0], dtype=torch.float64)  # on the camera centres: dropped
    key_points[0, 1, 1] = torch.tensor([200.0, 1.0, 0.0], dtype=torch.float64)  # far outside the image
    feature_maps = [torch.randn(b, n, c, 8, 16, generator=g, dtype=torch.float64),
                    torch.randn(b, n, c, 4, 8, generator=g, dtype=torch.float64),
                    torch.randn(b, n, c, 3, 5, generator=g, dtype=torch.float64)]
    weights = torch.rand(b, a, n, 3, k, grp, generator=g, dtype=torch.float64)
    fast = aggregate(feature_maps, project_points(key_points, proj, wh), weights)
    slow = aggregate_by_hand(feature_maps, key_points, proj, wh, weights)
    assert slow.abs().sum() > 0
    torch.testing.assert_close(fast, slow, atol=1e-5, rtol=0)


def test_aggregate_float32_and_gradients_reach_locations():
    g = torch.Generator().manual_seed(1)
    proj, wh = _camera_setup(1, 2, torch.float32)
    kp = (torch.randn(1, 4, 3, 3, generator=g) * 3 + torch.tensor([0.0, 8.0, 0.0])).requires_grad_(True)
    fm = [torch.randn(1, 2, 4, 8, 16, generator=g, requires_grad=True)]
    w = torch.rand(1, 4, 2, 1, 3, 2, generator=g, requires_grad=True)
    out = aggregate(fm, project_points(kp, proj, wh), w)
    ref = aggregate_by_hand([f.detach().double() for f in fm], kp.detach().double(), proj.double(), wh.double(),
                            w.detach().double())
    torch.testing.assert_close(out.double(), ref, atol=1e-5, rtol=0)
    out.square().sum().backward()
    for t in (kp, fm[0], w):
        assert torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0


def test_dfa_module_weights_residual_and_grads():
    torch.manual_seed(0)
    d, grp, lv, n = 16, 4, 2, 2
    dfa = DeformableFeatureAggregation(BoxKeyPointsGenerator(d, 2), d, grp, lv, n, attn_drop=0.15)
    torch.nn.init.normal_(dfa.weights_fc.weight, std=0.1)
    proj, wh = _camera_setup(2, n, torch.float32)
    f, e = torch.randn(2, 5, d), torch.randn(2, 5, d)
    anchor = torch.zeros(2, 5, 11)
    anchor[..., 1], anchor[..., 7] = 10.0, 1.0
    w = dfa.eval().get_weights(f, e, proj)
    assert w.shape == (2, 5, n, lv, 9, grp)
    torch.testing.assert_close(w.sum(dim=(2, 3, 4)), torch.ones(2, 5, grp))
    dfa.train()
    wd = dfa.get_weights(f, e, proj)
    kept = wd.sum(dim=(3, 5)) > 0  # (B, A, N, K): one decision per (camera, point), shared by levels and groups
    ratio = wd[..., :1, :, :1] / w[..., :1, :, :1]
    assert torch.allclose(ratio[ratio > 0], torch.tensor(1 / 0.85)) and (~kept).any()
    fmaps = [torch.randn(2, n, d, 8, 16), torch.randn(2, n, d, 4, 8)]
    out = dfa(f, anchor.requires_grad_(True), e, fmaps, proj, wh)
    assert out.shape == (2, 5, 2 * d) and torch.equal(out[..., d:], f)
    out.sum().backward()
    for name, p in dfa.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    add = DeformableFeatureAggregation(BoxKeyPointsGenerator(d, 0), d, grp, lv, n, residual_mode="add",
                                       use_camera_embed=False)
    assert add.eval()(f, anchor, e, fmaps, proj, wh).shape == (2, 5, d)


def test_box_key_points_by_hand():
    gen = BoxKeyPointsGenerator(8, num_learnable_pts=1)
    torch.nn.init.zeros_(gen.learnable_fc.weight)
    torch.nn.init.constant_(gen.learnable_fc.bias, 10.0)  # sigmoid -> ~1, offset ~ +0.5 of the size
    anchor = torch.tensor([[[1.0, 2.0, 0.5, math.log(4.0), math.log(2.0), math.log(1.0), 1.0, 0.0, 0, 0, 0]]])
    kp = gen(anchor, torch.zeros(1, 1, 8))  # yaw 90 deg: sin 1, cos 0
    assert kp.shape == (1, 1, 8, 3)
    torch.testing.assert_close(kp[0, 0, 0], torch.tensor([1.0, 2.0, 0.5]))
    torch.testing.assert_close(kp[0, 0, 1], torch.tensor([1.0, 2.0 + 0.45 * 4, 0.5]))  # +x of the box -> +y
    torch.testing.assert_close(kp[0, 0, 3], torch.tensor([1.0 - 0.45 * 2, 2.0, 0.5]))  # +y of the box -> -x
    o = 1 / (1 + math.exp(-10.0)) - 0.5  # learnable offset fraction on every axis
    torch.testing.assert_close(kp[0, 0, 7], torch.tensor([1.0 - o * 2, 2.0 + o * 4, 0.5 + o]))


def test_point_key_points_layout():
    gen = PointKeyPointsGenerator(8, num_sample=4, num_learnable_pts=3, fix_height=(0.0, 1.0), ground_height=-2.0)
    torch.nn.init.zeros_(gen.learnable_fc.weight)
    torch.nn.init.zeros_(gen.learnable_fc.bias)
    anchor = torch.arange(8.0).reshape(1, 1, 8)
    kp = gen(anchor, torch.zeros(1, 1, 8))
    assert gen.num_pts == 24 and kp.shape == (1, 1, 24, 3)
    kp = kp.reshape(4, 2, 3, 3)  # (point, height, learnable, xyz)
    torch.testing.assert_close(kp[2, 1, 0], torch.tensor([4.0, 5.0, -1.0]))
    torch.testing.assert_close(kp[3, 0, 2], torch.tensor([6.0, 7.0, -2.0]))
