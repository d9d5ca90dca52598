"""ResNet (torchvision key layout, weight loading, freezing), FPN, GridMask and the depth branch."""
from __future__ import annotations

import pytest
import torch

from ddeval.errors import InputError
from ddeval_plugins.sparse_perception import FPN, DenseDepthNet, GridMask, ResNet, load_torchvision_weights


def torchvision_resnet_shapes(depth: int) -> dict:
    """Key -> shape of torchvision's resnet{depth} state dict without fc, written from the published architecture."""
    counts = {18: [2, 2, 2, 2], 34: [3, 4, 6, 3], 50: [3, 4, 6, 3]}[depth]
    bottleneck = depth >= 50
    shapes = {"conv1.weight": (64, 3, 7, 7)}

    def bn(prefix, c):
        shapes.update({f"{prefix}.weight": (c,), f"{prefix}.bias": (c,), f"{prefix}.running_mean": (c,),
                       f"{prefix}.running_var": (c,), f"{prefix}.num_batches_tracked": ()})

    bn("bn1", 64)
    cin = 64
    for stage, n in enumerate(counts):
        width = 64 * 2 ** stage
        cout = width * (4 if bottleneck else 1)
        for b in range(n):
            p = f"layer{stage + 1}.{b}"
            if bottleneck:
                convs = [(cin, width, 1), (width, width, 3), (width, cout, 1)]
            else:
                convs = [(cin, width, 3), (width, width, 3)]
            for j, (ci, co, k) in enumerate(convs, start=1):
                shapes[f"{p}.conv{j}.weight"] = (co, ci, k, k)
                bn(f"{p}.bn{j}", co)
            if b == 0 and (stage > 0 or cin != cout):
                shapes[f"{p}.downsample.0.weight"] = (cout, cin, 1, 1)
                bn(f"{p}.downsample.1", cout)
            cin = cout
    return shapes


@pytest.mark.parametrize("depth", [18, 34, 50])
def test_state_dict_matches_torchvision_layout(depth):
    got = {k: tuple(v.shape) for k, v in ResNet(depth).state_dict().items()}
    assert got == torchvision_resnet_shapes(depth)


def _fake_torchvision_file(depth, with_nbt=True):
    g = torch.Generator().manual_seed(depth)
    state = {k: torch.randn(s, generator=g) if s else torch.tensor(7)
             for k, s in torchvision_resnet_shapes(depth).items() if with_nbt or "num_batches" not in k}
    state["fc.weight"], state["fc.bias"] = torch.randn(1000, 512 * (4 if depth >= 50 else 1)), torch.randn(1000)
    return state


@pytest.mark.parametrize("with_nbt", [True, False])
def test_torchvision_state_dict_round_trip(tmp_path, with_nbt):
    state = _fake_torchvision_file(18, with_nbt)
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    model = ResNet(18)
    load_torchvision_weights(model, str(path))
    own = model.state_dict()
    for k, v in state.items():
        if not k.startswith("fc."):
            assert torch.equal(own[k], v), k
    if not with_nbt:
        assert int(own["bn1.num_batches_tracked"]) == 0


def test_loading_wrong_architecture_lists_differences():
    state = _fake_torchvision_file(18)
    del state["layer1.0.conv1.weight"]
    state["layer9.weight"] = torch.zeros(1)
    with pytest.raises(InputError, match=r"layer1\.0\.conv1\.weight.*layer9\.weight"):
        load_torchvision_weights(ResNet(18), state)
    with pytest.raises(InputError, match="shape mismatches"):
        load_torchvision_weights(ResNet(34), _fake_torchvision_file(18))


def test_frozen_stages_and_norm_eval():
    m = ResNet(18, frozen_stages=1, norm_eval=False).train()
    assert not m.conv1.weight.requires_grad and not m.layer1[0].conv1.weight.requires_grad
    assert m.layer2[0].conv1.weight.requires_grad
    assert not m.bn1.training and not m.layer1[0].bn1.training and m.layer2[0].bn1.training
    m = ResNet(18, frozen_stages=-1, norm_eval=True).train()
    assert all(p.requires_grad for p in m.parameters())
    assert not any(mod.training for mod in m.modules() if isinstance(mod, torch.nn.BatchNorm2d))


def test_resnet_fpn_shapes_and_strides():
    backbone = ResNet(18, with_cp=True).train()
    x = torch.randn(1, 3, 32, 96, requires_grad=True)
    feats = backbone(x)
    assert [tuple(f.shape) for f in feats] == [(1, 64, 8, 24), (1, 128, 4, 12), (1, 256, 2, 6), (1, 512, 1, 3)]
    fpn = FPN(backbone.out_channels, 32, num_outs=4)
    outs = fpn(feats)
    assert [tuple(o.shape) for o in outs] == [(1, 32, 8, 24), (1, 32, 4, 12), (1, 32, 2, 6), (1, 32, 1, 3)]
    sum(o.sum() for o in outs).backward()
    for p in list(backbone.parameters()) + list(fpn.parameters()):
        assert p.grad is not None and torch.isfinite(p.grad).all()
    extra = FPN([8, 16], 8, num_outs=4)(
        [torch.randn(1, 8, 16, 16), torch.randn(1, 16, 8, 8)])
    assert [o.shape[-1] for o in extra] == [16, 8, 4, 2]


def test_fpn_top_down_is_nearest_upsample_plus_lateral():
    fpn = FPN([2, 3], 4, num_outs=2)
    for conv in fpn.fpn_convs:  # identity 3x3 output convs expose the laterals
        torch.nn.init.zeros_(conv.conv.weight)
        for c in range(4):
            conv.conv.weight.data[c, c, 1, 1] = 1.0
    c3, c4 = torch.randn(1, 2, 4, 6), torch.randn(1, 3, 2, 3)
    out = fpn([c3, c4])
    lat3, lat4 = fpn.lateral_convs[0](c3), fpn.lateral_convs[1](c4)
    up = lat4.repeat_interleave(2, dim=2).repeat_interleave(2, dim=3)
    torch.testing.assert_close(out[0], lat3 + up)
    torch.testing.assert_close(out[1], lat4)


def test_grid_mask_one_mask_for_the_batch_and_eval_identity():
    gm = GridMask(prob=1.0, generator=torch.Generator().manual_seed(3))
    x = torch.ones(4, 3, 32, 48)
    assert torch.equal(gm.eval()(x), x)
    y = gm.train()(x)
    assert set(y.unique().tolist()) <= {0.0, 1.0} and 0 < y.mean() < 1
    assert torch.equal(y, y[:1, :1].expand_as(y))
    mask = GridMask(prob=1.0, mode=1, generator=torch.Generator().manual_seed(0)).make_mask(32, 32)
    stripe_rows = (mask == 1).all(dim=1)  # mode 1 keeps the full grid lines
    assert stripe_rows.any() and not stripe_rows.all()


def test_depth_branch_prediction_and_loss():
    net = DenseDepthNet(embed_dims=4, num_depth_layers=2, loss_weight=0.2)
    for layer in net.depth_layers:
        torch.nn.init.zeros_(layer.weight)
        torch.nn.init.constant_(layer.bias, float(torch.log(torch.tensor(10.0))))
    feats = [torch.randn(1, 2, 4, 4, 6), torch.randn(1, 2, 4, 2, 3), torch.randn(1, 2, 4, 1, 2)]
    preds = net(feats, focal=torch.tensor([[100.0, 200.0]]))
    assert [tuple(p.shape) for p in preds] == [(2, 1, 4, 6), (2, 1, 2, 3)]
    torch.testing.assert_close(preds[0][1], torch.full((1, 4, 6), 20.0))
    gt0 = torch.full((1, 2, 4, 6), -1.0)
    gt0[0, 0, 0, 0], gt0[0, 1, 0, 0] = 12.0, 25.0  # errors 2 and 5
    gt1 = torch.full((1, 2, 2, 3), -1.0)
    gt1[0, 0, 1, 1] = 70.0  # pred 10, |10 - 70| = 60
    loss = net.loss(preds, [gt0, gt1]).detach()
    expected = (2 + 5) / (2 * 2) * 0.2 + 60 / max(1, 1 * 2) * 0.2
    assert abs(loss.item() - expected) < 1e-5
