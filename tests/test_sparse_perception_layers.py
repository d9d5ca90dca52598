"""Decoder ops: order validation, attention semantics, FFN, encoders, refinement; a tiny det + map decoder
pass (ops run in the reference order) with finite gradients for every trainable parameter."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from ddeval.errors import InputError
from ddeval_plugins.sparse_perception import (AsymmetricFFN, BoxAnchorEncoder, BoxRefinement, DecoderLayers,
                                              InstanceBank, MultiheadAttention, PointAnchorEncoder,
                                              det_layer_builders, graph_attention, map_layer_builders,
                                              project_box_anchors, sparse4d_operation_order)


def test_operation_orders_and_validation():
    det = sparse4d_operation_order(6, 1)
    assert det[:4] == ["deformable", "ffn", "norm", "refine"] and det[4:11] == ["temp_gnn", "gnn", "norm",
                                                                              "deformable", "ffn", "norm", "refine"]
    assert len(det) == 4 + 5 * 7 and det.count("refine") == 6
    mp = sparse4d_operation_order(6, 1, first_gnn=True)
    assert mp[:2] == ["gnn", "norm"] and len(mp) == 6 + 5 * 7
    with pytest.raises(InputError, match=r"operation_order\[1\].*temp_gnn, gnn, norm, deformable, ffn, refine.*'gnnn'"):
        DecoderLayers(["norm", "gnnn", "refine"], det_layer_builders(8, 2, 1, 1))
    with pytest.raises(InputError, match="builder"):
        DecoderLayers(["norm", "refine"], {"norm": lambda: nn.LayerNorm(8)})


def test_attention_identity_defaults_and_decoupling():
    torch.manual_seed(0)
    attn = MultiheadAttention(8, 2).eval()
    q, pos = torch.randn(2, 5, 8), torch.randn(2, 5, 8)
    ref = nn.MultiheadAttention(8, 2, batch_first=True)
    ref.in_proj_weight.data, ref.in_proj_bias.data = attn.attn.in_proj_weight.data, attn.attn.in_proj_bias.data
    ref.out_proj.load_state_dict(attn.attn.out_proj.state_dict())
    expected = q + ref(q + pos, q + pos, q, need_weights=False)[0]  # key = query (+ pos), value = query
    torch.testing.assert_close(attn(q, value=q, query_pos=pos), expected)
    big = MultiheadAttention(16, 2).eval()
    fb, fa = nn.Linear(8, 16, bias=False), nn.Linear(16, 8, bias=False)
    out = graph_attention(big, q, value=q, query_pos=pos, fc_before=fb, fc_after=fa)
    qq = torch.cat([q, pos], -1)
    torch.testing.assert_close(out, fa(big(qq, qq, fb(q))))
    # no history: key' = value' = cat[query, pos] (not fc_before)
    torch.testing.assert_close(graph_attention(big, q, None, None, pos, None, fb, fa), fa(big(qq, qq, qq)))


def test_asymmetric_ffn_identity_from_normalised_input():
    ffn = AsymmetricFFN(8, 4, 16, ffn_drop=0.0)
    x = torch.randn(3, 8)
    xn = ffn.pre_norm(x)
    torch.testing.assert_close(ffn(x), ffn.identity_fc(xn) + ffn.layers(xn))
    assert isinstance(ffn.identity_fc, nn.Linear)


def test_encoders_and_refinement():
    enc = BoxAnchorEncoder((16, 4, 4, 8))
    assert enc(torch.randn(2, 3, 11)).shape == (2, 3, 32)
    assert PointAnchorEncoder(8, 4)(torch.randn(2, 3, 8)).shape == (2, 3, 8)
    ref = BoxRefinement(8, 11, 10)
    torch.nn.init.zeros_(ref.layers[-2].weight)
    ref.layers[-2].bias.data = torch.arange(11.0)
    anchor = torch.randn(2, 3, 11)
    box, cls, q = ref(torch.randn(2, 3, 8), anchor, torch.randn(2, 3, 8), torch.tensor([0.5, 2.0]))
    torch.testing.assert_close(box[..., :8], anchor[..., :8] + torch.arange(8.0))
    torch.testing.assert_close(box[0, :, 8:], anchor[0, :, 8:] + torch.arange(8.0, 11) / 0.5)
    torch.testing.assert_close(box[1, :, 8:], anchor[1, :, 8:] + torch.arange(8.0, 11) / 2.0)
    assert cls.shape == (2, 3, 10) and q.shape == (2, 3, 2)
    torch.testing.assert_close(ref.cls_layers[-1].bias, torch.full((10,), -float(np.log(99.0))))


def _run_decoder(layers, bank, encoder, fmaps, proj, wh, fc_before=None, fc_after=None, time_interval=None):
    """Reference op semantics, written for the test: returns the per-layer (anchor, cls, quality)."""
    b = proj.shape[0]
    T = torch.eye(4, dtype=torch.float64).expand(b, 4, 4)
    feat, anchor, tf, ta, dt = bank.get(b, torch.zeros(b, dtype=torch.float64), T, T)
    embed = encoder(anchor)
    t_embed = encoder(ta) if ta is not None else None
    preds = []
    for op, layer in zip(layers.operation_order, layers):
        if op == "temp_gnn":
            feat = graph_attention(layer, feat, tf, tf, embed, t_embed, fc_before, fc_after)
        elif op == "gnn":
            feat = graph_attention(layer, feat, None, feat, embed, None, fc_before, fc_after)
        elif op in ("norm", "ffn"):
            feat = layer(feat)
        elif op == "deformable":
            feat = layer(feat, anchor, embed, fmaps, proj, wh)
        else:
            anchor, cls, q = layer(feat, anchor, embed, dt)
            preds.append((anchor, cls, q))
            if len(preds) == 1:
                feat, anchor = bank.update(feat, anchor, cls)
            embed = encoder(anchor)
            if len(preds) > 1 and t_embed is not None:
                t_embed = embed[:, :bank.num_temp_instances]
    bank.cache(feat, anchor, cls, torch.zeros(b, dtype=torch.float64), T)
    return preds


def _tiny_inputs(d=16, n=2):
    proj = torch.eye(4).expand(1, n, 4, 4).clone()
    proj[:, :, :3, :3] = torch.tensor([[10.0, 0, 16], [0, 10.0, 8], [0, 0, 1]]) @ torch.tensor(
        [[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    wh = torch.tensor([32.0, 16.0]).expand(1, n, 2)
    fmaps = [torch.randn(1, n, d, 8, 16, requires_grad=True), torch.randn(1, n, d, 4, 8, requires_grad=True)]
    return fmaps, proj, wh


def _unzero_dfa_weights(layers):
    """The DFA weight fc starts at zero (reference init), which blocks the camera-encoder gradient; perturb it."""
    for layer in layers:
        if hasattr(layer, "weights_fc"):
            torch.nn.init.normal_(layer.weights_fc.weight, std=0.05)


def _assert_grads(modules):
    for mod in modules:
        for name, p in mod.named_parameters():
            if p.requires_grad:
                assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name


def test_tiny_det_decoder_forward_backward():
    torch.manual_seed(0)
    d = 16
    anchors = np.zeros((6, 11), np.float32)
    anchors[:, :3] = np.random.default_rng(0).uniform(-3, 3, (6, 3)) + [0, 8, 0]
    anchors[:, 7] = 1.0
    bank = InstanceBank(anchors, d, num_temp_instances=2, projector=project_box_anchors, feat_grad=False)
    bank.instance_feature.data.normal_()  # the fixed zero feature would give the first key-point fc zero grads
    encoder = BoxAnchorEncoder((4, 4, 4, 4))  # LayerNorm over 2 dims has zero gradient
    layers = DecoderLayers(sparse4d_operation_order(3, 1), det_layer_builders(d, 4, 2, 2, num_classes=3))
    _unzero_dfa_weights(layers)
    fb, fa = nn.Linear(d, 2 * d, bias=False), nn.Linear(2 * d, d, bias=False)
    fmaps, proj, wh = _tiny_inputs(d)
    with torch.no_grad():  # first frame fills the cache
        _run_decoder(layers, bank, encoder, fmaps, proj, wh, fb, fa)
    preds = _run_decoder(layers, bank, encoder, fmaps, proj, wh, fb, fa)
    assert len(preds) == 3 and preds[-1][0].shape == (1, 6, 11) and preds[-1][1].shape == (1, 6, 3)
    sum(a.sum() + c.sum() + q.sum() for a, c, q in preds).backward()
    _assert_grads([layers, encoder, fb, fa])
    assert bank.anchor.grad is not None and torch.isfinite(bank.anchor.grad).all()


def test_tiny_map_decoder_forward_backward():
    torch.manual_seed(1)
    d = 16
    anchors = np.stack([np.stack([np.full(4, x), np.linspace(4, 12, 4)], -1) for x in (-2.0, 0.0, 2.0)])
    bank = InstanceBank(anchors, d, num_temp_instances=0)
    encoder = PointAnchorEncoder(d, 4)
    builders = map_layer_builders(d, 4, 2, 2, num_classes=3, num_sample=4, num_learnable_pts=2,
                                  fix_height=(0.0, 0.5))
    layers = DecoderLayers(sparse4d_operation_order(2, 1, first_gnn=True), builders)
    _unzero_dfa_weights(layers)
    fmaps, proj, wh = _tiny_inputs(d)
    preds = _run_decoder(layers, bank, encoder, fmaps, proj, wh)
    assert preds[-1][0].shape == (1, 3, 8) and preds[-1][2] is None
    sum(a.sum() + c.sum() for a, c, _ in preds).backward()
    _assert_grads([layers, encoder, bank])
    assert all(torch.isfinite(f.grad).all() for f in fmaps)
