"""Stage-1 model: Sparse4DHead against the op loop of test_sparse_perception_layers, temporal bank rules and ids,
the two configs (build, parameter counts against spec §4.2, forward / backward), and a tiny training run on one
synthetic sample whose loss falls."""
from __future__ import annotations

import copy
import dataclasses
import math
import os
import time

import numpy as np
import pytest
import torch

from ddeval.anchors.io import save_anchors
from ddeval.config import load_config
from ddeval.errors import InputError
from ddeval_plugins.sparse_perception.configs import init_det_anchors, init_map_anchors
from ddeval_plugins.sparse_perception.head import build_det_head, build_map_head
from engine_utils import ROOT, engine_infos, torch_threads
from test_sparse_perception_layers import _run_decoder, _tiny_inputs, _unzero_dfa_weights

TINY = os.path.join(ROOT, "configs", "tiny_stage1.py")
SMALL = os.path.join(ROOT, "configs", "sparsedrive_small_stage1.py")


def _metas(proj, wh, t=0.0):
    b = proj.shape[0]
    eye = torch.eye(4, dtype=torch.float64).expand(b, 4, 4)
    return {"projection_mat": proj, "image_wh": wh, "timestamp": torch.full((b,), t, dtype=torch.float64),
            "T_global": eye, "T_global_inv": eye}


def _tiny_det_head(d=16):
    anchors = np.zeros((6, 11), np.float32)
    anchors[:, :3] = np.random.default_rng(0).uniform(-3, 3, (6, 3)) + [0, 8, 0]
    anchors[:, 7] = 1.0
    head = build_det_head(anchors, d, num_decoder=3, num_temp_instances=2, num_groups=4, num_levels=2, num_cams=2,
                          num_classes=3, encoder_dims=(4, 4, 4, 4), num_learnable_pts=6)
    head.instance_bank.instance_feature.data.normal_()
    _unzero_dfa_weights(head.layers)
    return head


def test_det_head_matches_reference_op_loop_over_two_frames():
    torch.manual_seed(0)
    head = _tiny_det_head().eval()
    ref = copy.deepcopy(head)
    fmaps, proj, wh = _tiny_inputs(16)
    with torch.no_grad():
        for frame in range(2):
            out = head(fmaps, _metas(proj, wh))
            expected = _run_decoder(ref.layers, ref.instance_bank, ref.anchor_encoder, fmaps, proj, wh,
                                    ref.fc_before, ref.fc_after)
            assert len(out.prediction) == 3
            for got_a, got_c, got_q, (a, c, q) in zip(out.prediction, out.classification, out.quality,
                                                       expected):
                torch.testing.assert_close(got_a, a)
                torch.testing.assert_close(got_c, c)
                torch.testing.assert_close(got_q, q)
            assert head.instance_bank.cached_feature.shape == (1, 2, 16)
    assert bool(head.instance_bank.mask.all())  # dt = 0 s: history used
    assert out.instance_feature.shape == (1, 6, 16) and out.anchor_embed.shape == (1, 6, 16)


def test_det_head_temporal_rules_and_instance_ids():
    torch.manual_seed(1)
    head = _tiny_det_head().eval()
    fmaps, proj, wh = _tiny_inputs(16)
    with torch.no_grad():
        first = head(fmaps, _metas(proj, wh, 0.0))
        ids1 = first.instance_id
        assert (ids1 >= 0).all() and len(set(ids1[0].tolist())) == 6  # every instance gets a new id
        kept = set(head.instance_bank.instance_id[0, :2].tolist())
        second = head(fmaps, _metas(proj, wh, 0.5))
        assert bool(head.instance_bank.mask.all())
        torch.testing.assert_close(second.time_interval, torch.tensor([0.5]))
        assert set(second.instance_id[0, :2].tolist()) == kept  # cached instances keep their ids
        assert int(second.instance_id[0, 2:].min()) >= 6  # the others get fresh ones
        third = head(fmaps, _metas(proj, wh, 5.0))  # |dt| > 2 s: a sequence break
        assert not bool(head.instance_bank.mask.any())
        torch.testing.assert_close(third.time_interval, torch.tensor([0.5]))  # the default interval
        assert int(third.instance_id.min()) >= 6 + 4  # no id carried across the break


@pytest.mark.parametrize("task", ["det", "map"])
@pytest.mark.parametrize("training", [False, True])
def test_exported_anchor_embed_is_the_embed_of_the_final_anchors(task, training):
    """Issue 18: the head exports anchor_encoder(final prediction) (the reference re-encodes after every refine, the
    last one included), recomputed here with a copy of the encoder; not the embed of the last layer's input."""
    torch.manual_seed(3)
    if task == "det":
        head = _tiny_det_head()
    else:
        head = build_map_head(init_map_anchors(5, 20), 16, num_decoder=3, num_temp_instances=2, num_groups=4,
                              num_levels=2, num_cams=2, num_learnable_pts=1, fix_height=(0.0,))
        _unzero_dfa_weights(head.layers)
    head.train(training)
    encoder = copy.deepcopy(head.anchor_encoder)
    fmaps, proj, wh = _tiny_inputs(16)
    with torch.no_grad():
        for frame in range(2):  # the second frame runs the temporal path (cached instances, temp_gnn)
            out = head(fmaps, _metas(proj, wh, 0.5 * frame))
            assert len(out.prediction) == 3
            torch.testing.assert_close(out.anchor_embed, encoder(out.prediction[-1]), rtol=0, atol=0)
            stale = encoder(out.prediction[-2])  # what the last layer read (its input anchors)
            assert (out.anchor_embed - stale).abs().max() > 1e-4
    assert bool(head.instance_bank.mask.all())


def test_map_head_loss_all_layers():
    torch.manual_seed(2)
    anchors = init_map_anchors(5, 20)
    head = build_map_head(anchors, 16, num_decoder=2, num_groups=4, num_levels=2, num_cams=2, num_learnable_pts=1,
                          fix_height=(0.0,)).train()
    fmaps, proj, wh = _tiny_inputs(16)
    out = head(fmaps, _metas(proj, wh))
    assert out.prediction[-1].shape == (1, 5, 40) and out.quality == [None, None]
    gt = torch.stack([torch.full((20,), 1.0), torch.linspace(-5, 5, 20)], -1)
    perms = torch.stack([gt, gt.flip(0)] + [torch.full_like(gt, 1e5)] * 36)[None]
    losses = head.loss(out, [torch.tensor([1])], [perms])
    assert sorted(losses) == [f"loss_map_{n}_{i}" for n in ("cls", "line") for i in (0, 1)]
    assert all(torch.isfinite(v) for v in losses.values())
    sum(losses.values()).backward()
    assert head.instance_bank.anchor.grad is not None
    dec = head.decode(out)
    assert dec[0]["vectors"].shape == (15, 20, 2)  # top-k over the 5 x 3 (instance, class) pairs


def _fake_batch(b=1, w=128, h=64, t=0.0):
    """Six cameras around the ego, looking outward in the xy plane (lidar frame), f = 50 px; one box, one line."""
    proj = torch.eye(4).expand(b, 6, 4, 4).clone()
    k = torch.tensor([[50.0, 0, w / 2], [0, 50.0, h / 2], [0, 0, 1]])
    for c in range(6):
        a = c * math.pi / 3
        r = torch.tensor([[math.sin(a), -math.cos(a), 0], [0, 0, -1.0], [math.cos(a), math.sin(a), 0]])
        proj[:, c, :3, :3] = k @ r
    eye = torch.eye(4, dtype=torch.float64).expand(b, 4, 4)
    line = torch.stack([torch.full((20,), 2.0), torch.linspace(-10, 10, 20)], -1)
    return {"img": torch.randn(b, 6, 3, h, w), "projection_mat": proj,
            "image_wh": torch.tensor([float(w), float(h)]).expand(b, 6, 2),
            "timestamp": torch.full((b,), t, dtype=torch.float64), "T_global": eye, "T_global_inv": eye,
            "gt_bboxes_3d": [torch.tensor([[5.0, 10.0, -1.0, 4.0, 2.0, 1.5, 0.3, 1.0, 0.0]])] * b,
            "gt_labels_3d": [torch.tensor([0])] * b, "gt_map_labels": [torch.tensor([1])] * b,
            "gt_map_pts": [torch.stack([line, line.flip(0)] * 19)[None]] * b,
            "gt_depth": [torch.rand(b, 6, h // s, w // s) * 20 for s in (4, 8, 16)],
            "focal": torch.full((b, 6), 50.0), "token": ["t"] * b}


def test_small_config_reference_sizes_and_forward_backward(tmp_path):
    exp = load_config(SMALL)
    cfg = exp.model
    assert (cfg.depth, cfg.num_decoder, cfg.num_det_anchors, cfg.num_map_anchors) == (50, 6, 900, 100)
    assert exp.data.input_size == (704, 256) and exp.data.batch_size == 64 and exp.train.iterations == 43900
    meta = {"format_version": 1, "frame": "lidar", "dt": None, "horizon": None, "groups": None, "source": "test",
            "source_sha256": "", "seed": 0, "n_init": 1, "inertia": 0.0, "counts": [], "ddeval_version": "test"}
    det = save_anchors(tmp_path / "kmeans_det_900.npz", init_det_anchors(900),
                       dict(meta, kind="det", k=900, shape=[900, 11]))
    mp = save_anchors(tmp_path / "kmeans_map_100.npz", init_map_anchors(100),
                      dict(meta, kind="map", k=100, shape=[100, 20, 2]))
    with pytest.raises(InputError, match="kind 'det'"):  # a map file where det anchors are expected
        dataclasses.replace(cfg, det_anchors=str(mp), pretrained=None).build()
    with torch_threads(1):
        torch.manual_seed(0)
        model = dataclasses.replace(cfg, det_anchors=str(det), map_anchors=str(mp), pretrained=None).build()
        assert model.anchor_metadata["det"]["path"] == str(det)
        counts = model.num_parameters()
        print("sparsedrive_small_stage1 parameters:", counts)
        # spec/model.md §4.2 derived counts: 23.51 M, 3.34 M, 771, 21.30 M, 27.52 M, total ~75.7 M
        assert counts["backbone"] == 23_508_032 and counts["neck"] == 3_344_384 and counts["depth_net"] == 771
        assert round(counts["det_head"] / 1e4) == 2130 and round(counts["map_head"] / 1e4) == 2752
        assert round(counts["total"] / 1e5) == 757
        # forward / backward at the reference widths, but 2 layers, 300 det and 20 map anchors: the full map decoder
        # samples 100 x 300 key points x 6 cameras x 4 levels per layer (about 60 s of CPU for one step), and 900 det
        # anchors cost twice the 300's CPU (17.9 against 8.3 s on a loaded core, 2026-12-24) for the same code path
        model = dataclasses.replace(cfg, num_decoder=2, det_anchors=None, num_det_anchors=300,
                                    num_det_temp_instances=200, num_map_anchors=20, map_anchors=None,
                                    pretrained=None).build().train()
        losses = model.loss(_fake_batch())
        assert len(losses) == 2 * 4 + 2 * 2 + 1 and all(torch.isfinite(v) for v in losses.values())
        sum(losses.values()).backward()
        assert model.det_head.instance_bank.anchor.grad is not None


def test_tiny_config_predict_and_no_plan():
    exp = load_config(TINY)
    assert exp.model.depth == 18 and exp.data.loader == "images" and exp.data.input_size == (352, 128)
    with torch_threads(1):
        torch.manual_seed(0)
        model = exp.model.build().eval()
        print("tiny_stage1 parameters:", model.num_parameters())
        res = model.predict(_fake_batch(w=352, h=128))
        assert res[0]["boxes_3d"].shape == (60, 10) and res[0]["vectors"].shape == (10, 20, 2)
        assert res[0]["instance_ids"].shape == (60,) and res[0]["token"] == "t"
        pred = model(_fake_batch(w=352, h=128))  # eval mode: one Prediction per call; stage 1 has no plan
        assert pred.plan is None and len(pred.detection) == len(pred.map) == 1
        assert pred.detection[0].boxes.shape == (60, 9) and pred.map[0].points.shape == (10, 20, 2)
        with pytest.raises(TypeError, match="no plan"):
            model.plan(_fake_batch(w=352, h=128))
        with pytest.raises(InputError, match="projection_mat"):
            model.predict({"img": torch.zeros(1, 6, 3, 64, 128)})


def test_tiny_training_loss_falls_on_one_sample(tiny_root, tmp_path_factory):
    from ddeval.data.collate import collate
    from ddeval.data.dataset import DatasetConfig, NuScenesE2EDataset

    infos = engine_infos(tiny_root, tmp_path_factory)
    exp = load_config(TINY)
    # half the config's 352 x 128 input: the same model, 28.5 s of CPU for the 20 steps against 69 s (2026-12-23);
    # stem and layer1-3 frozen (layer4, the neck and both heads learn): backward skips the high-resolution
    # convolutions, 1.34 s of CPU per step against 2.02 (2026-12-24, back to back)
    ds = NuScenesE2EDataset(os.path.join(infos, "train.pkl"), DatasetConfig(input_wh=(176, 64)), train=True, seed=0)
    batch = collate([ds[{"index": 3, "aug_seed": 0}]])
    assert len(batch["gt_labels_3d"][0]) > 0 and len(batch["gt_map_labels"][0]) > 0
    torch.manual_seed(0)
    model = dataclasses.replace(exp.model, grid_mask_prob=0.0, frozen_stages=3).build().train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.0)
    totals, cls_depth, cpu = [], [], []
    for _ in range(20):
        t0 = time.process_time()
        opt.zero_grad()
        losses = model.loss(batch)
        total = sum(v for k, v in losses.items() if "loss" in k)
        assert torch.isfinite(total), {k: float(v) for k, v in losses.items()}
        total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 25.0)
        opt.step()
        totals.append(float(total.detach()))
        cls_depth.append(sum(float(v.detach()) for k, v in losses.items() if "_cls_" in k or k == "loss_depth"))
        cpu.append(time.process_time() - t0)
    print(f"tiny_stage1 losses {totals[0]:.3f} -> max {max(totals):.3f} -> {totals[-1]:.3f}; cls + depth "
          f"{cls_depth[0]:.3f} -> {cls_depth[-1]:.3f}; CPU s/iter {np.median(cpu):.3f}")
    # The box / line losses only count predictions whose score passes 0.05 (cls_threshold_to_reg), so they switch on
    # as the classifier learns and the total first rises; the ungated terms fall from the start, the total after.
    assert np.mean(cls_depth[-3:]) < 0.5 * np.mean(cls_depth[:3])
    assert np.mean(totals[-3:]) < 0.9 * max(totals[3:10])
