"""Frozen-perception training on cached features (issue #12): `ddeval cache-features` stores the stage-2 planner's
inputs per sample (round trip: equal to the live ones, float16 maps aside), refuses damaged or mismatched caches,
and `data.loader="features"` trains only the planner and tests like the live model."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
from engine_utils import ROOT, cache_splits, torch_threads

from ddeval.config import load_config
from ddeval.data import feature_cache as fc
from ddeval.engine import checkpoint as ck
from ddeval.engine.loaders import build_source, scene_batches, to_device
from ddeval.engine.inference import scene_stream
from ddeval.engine.test import run_test
from ddeval.engine.distributed import DistContext
from ddeval.engine.train import train
from ddeval.errors import InputError
from ddeval_plugins.motion_planning.losses import head_losses

STAGE2 = os.path.join(ROOT, "configs", "tiny_stage2.py")
#: The reduced tiny perception of tests/test_two_stage.py (0.2 s per stage-1 iteration on one core).
SMALL = ["model.embed_dims=32", "model.det_encoder_dims=(16,4,4,8)", "model.num_det_anchors=24",
         "model.num_det_temp_instances=12", "model.det_num_output=24", "model.num_map_anchors=6",
         "data.input_size=(176,64)", "data.batch_size=2", "train.deterministic=True", "train.warmup_iters=1",
         "train.log_interval=1", "train.checkpoint_interval=1", "model.ego_feature_map_scale=(2,6)",
         "model.num_det=12"]


def _exp(infos: str, *extra: str):
    return load_config(STAGE2, SMALL + [f"data.infos_dir={infos}", *extra])


def _features(infos: str, cache: str, *extra: str):
    return _exp(infos, "data.loader=features", f"data.features_dir={cache}", *extra)


@pytest.fixture(scope="module")
def cache(infos, small_stage1, tmp_path_factory):
    return cache_splits(_exp(infos), small_stage1, str(tmp_path_factory.mktemp("fc_cache") / "features"))


@pytest.fixture(scope="module")
def features_run(infos, cache, tmp_path_factory):
    wd = str(tmp_path_factory.mktemp("fc_run") / "s2f")
    with torch_threads(1):
        train(_features(infos, cache, "train.iterations=3"), wd, device="cpu", progress=False)
    return wd


def _stage1_model(infos, small_stage1):
    model = _exp(infos).model.build()
    ck.load_init_weights(model, ck.WorkDir(small_stage1).latest())
    return model.eval()


def _stream(model, source):
    """(indices, batch) of a split scene by scene, the model reset at every scene start (as `ddeval test`)."""
    batches = scene_batches(source, 1, 0, 1)
    return scene_stream(model, source, batches, DistContext(), progress=False)


def test_cache_layout_and_sample_order(infos, cache):
    split = fc.split_dir(cache, "train")
    assert sorted(os.listdir(split)) == [fc.MANIFEST, fc.SAMPLES] and not any("tmp" in n for n in os.listdir(cache))
    opened = fc.open_feature_cache(cache, "train")
    m = opened.manifest
    assert m["format_version"] == fc.FORMAT_VERSION
    assert m["num_samples"] == len(os.listdir(os.path.join(split, fc.SAMPLES))) == 10
    images = build_source(_exp(infos).data, "train", train=True)
    feats = build_source(_features(infos, cache).data, "train", train=True)
    assert feats.tokens == images.tokens and np.array_equal(feats.groups, images.groups)
    assert np.array_equal(feats.scene_id, images.scene_id)
    assert m["fields"]["feature_map_3"] == {"dtype": "float16", "batched": True}
    assert m["fields"]["det_indices"]["batched"] is False and m["fields"]["T_global"]["dtype"] == "float64"
    assert m["bytes"] == sum(os.path.getsize(os.path.join(split, e["file"])) for e in m["samples"])


def test_round_trip_cached_planner_inputs_equal_live_ones(infos, small_stage1, cache):
    """Every cached field equals the live `planner_inputs` of the same frame (float32 / int64 / float64 exactly, the
    maps to float16 rounding), and the planner's losses and plans from the cache equal the live ones up to the
    float16 maps' effect; detection decoded from the cache is the live one."""
    model = _stage1_model(infos, small_stage1)
    source = build_source(_exp(infos).data, "val", train=False)
    opened = fc.open_feature_cache(cache, "val")
    live_losses, live_plans, live_boxes = [], [], []
    with torch.inference_mode(), torch_threads(1):  # the thread count of the cache's run: the same float sums
        for indices, batch in _stream(model, source):
            live = model.planner_inputs(to_device(batch, torch.device("cpu")))
            stored = opened.load(indices[0])
            assert sorted(stored) == sorted(live)
            for name, value in live.items():
                want = value[0] if isinstance(value, list) else torch.as_tensor(value)[0]
                if name.startswith(fc.HALF_PREFIX):
                    assert stored[name].dtype == torch.float16 and torch.equal(stored[name], want.half())
                else:
                    assert stored[name].dtype == want.dtype and torch.equal(stored[name], want), name
        for _, batch in _stream(model, source):  # the joint path's planner losses (no depth targets at test time)
            out, mp = model.run(batch)
            model.det_head.loss(out.det, batch["gt_labels_3d"], batch["gt_bboxes_3d"])
            live_losses.append(head_losses(mp.motion_classification, mp.motion_prediction, mp.plan_classification,
                                           mp.plan_prediction, mp.plan_status, model.det_head.last_indices, batch)[0])
        for _, batch in _stream(model, source):
            pred = model(batch)
            live_plans.append(pred.plan.candidates)
            live_boxes.append(pred.detection[0].boxes)
        feats = build_source(_features(infos, cache).data, "val", train=False)
        cached_losses = [model.loss(batch) for _, batch in _stream(model, feats)]
        preds = [model(batch) for _, batch in _stream(model, feats)]
    for live, cached in zip(live_losses, cached_losses):
        assert len(live) >= 5 and sorted(cached) == sorted(live)
        for k in live:
            assert torch.allclose(cached[k], live[k], rtol=1e-3, atol=1e-4), (k, cached[k], live[k])
    for plan, boxes, pred in zip(live_plans, live_boxes, preds):
        assert torch.allclose(pred.plan.candidates, plan, atol=1e-3)
        assert torch.equal(pred.detection[0].boxes, boxes)


def test_a_version_1_cache_is_refused_with_the_reason(tmp_path):
    """Version 1 caches hold the stale anchor embeds (issue 18): refused, the reason and the fix named."""
    split = tmp_path / "features" / "val"
    split.mkdir(parents=True)
    (split / fc.MANIFEST).write_text(json.dumps({"format": fc.FORMAT, "format_version": 1, "split": "val",
                                                 "samples": [], "fields": {}}))
    assert fc.FORMAT_VERSION == 2
    with pytest.raises(InputError, match=r"expected format 'ddeval-feature-cache' version 2, found "
                                         r"'ddeval-feature-cache' version 1 \(version 1, before issue 18, stored the "
                                         r"det / map anchor embeds of the last decoder layer's input anchors; "
                                         r"version 2 stores those of the final \(refined\) anchors, which stage 2 "
                                         r"reads\); re-create it with `ddeval cache-features .*--overwrite`"):
        fc.open_feature_cache(str(tmp_path / "features"), "val")


def test_damaged_or_mismatched_caches_are_refused(infos, small_stage1, cache, tmp_path):
    import shutil

    copy = str(tmp_path / "features")
    shutil.copytree(cache, copy)
    split = fc.split_dir(copy, "val")
    manifest = json.load(open(os.path.join(split, fc.MANIFEST)))
    first = os.path.join(split, manifest["samples"][0]["file"])
    data = bytearray(open(first, "rb").read())
    data[-30] ^= 0xFF  # same size, other bytes
    open(first, "wb").write(bytes(data))
    with pytest.raises(InputError, match=r"feature cache file .*000000\.npz: expected SHA-256 .*\(the file changed"):
        fc.open_feature_cache(copy, "val").load(0)
    open(first, "wb").write(bytes(data[:100]))
    with pytest.raises(InputError, match=r"000000\.npz: expected \d+ bytes .*found 100 bytes .*--overwrite"):
        fc.open_feature_cache(copy, "val")
    bumped = dict(manifest, format_version=fc.FORMAT_VERSION + 1)
    open(os.path.join(split, fc.MANIFEST), "w").write(json.dumps(bumped))
    with pytest.raises(InputError, match=rf"expected format 'ddeval-feature-cache' version {fc.FORMAT_VERSION}, "
                                         rf"found .*version {fc.FORMAT_VERSION + 1}"):
        fc.open_feature_cache(copy, "val")
    with pytest.raises(InputError, match=r"split 'test': expected a feature cache .*found caches of splits"):
        fc.open_feature_cache(copy, "test")
    opened = fc.open_feature_cache(cache, "val")
    model = _stage1_model(infos, small_stage1)
    fc.check_compatible(opened, _exp(infos), model)  # the config and weights it was made with
    with pytest.raises(InputError, match=r"expected one made with this config's perception .*model\.det_num_output: "
                                         r"24 -> 20"):
        fc.check_compatible(opened, _exp(infos, "model.det_num_output=20"), model)
    with torch.no_grad():
        model.det_head.anchor_encoder.pos_fc[0].weight.add_(1e-3)
    with pytest.raises(InputError, match=r"expected perception weights with digest .* found a model whose"):
        fc.check_compatible(opened, _exp(infos), model)


def test_training_on_features_changes_only_the_planner(infos, small_stage1, cache, features_run):
    s1 = torch.load(ck.WorkDir(small_stage1).latest(), weights_only=True)["model"]
    s2 = torch.load(ck.WorkDir(features_run).latest(), weights_only=True)
    weights = {k: v for k, v in s2["model"].items() if not k.endswith("_extra_state")}
    perception = [k for k in weights if not k.startswith("motion_plan_head.")]
    assert perception and all(torch.equal(weights[k], s1[k]) for k in perception)
    fresh = _exp(infos).model.build().state_dict()
    changed = [k for k in weights if k.startswith("motion_plan_head.") and not torch.equal(weights[k], fresh[k])]
    assert len(changed) > 50
    names = [n for g in s2["optimizer"]["param_groups"] for n in g["param_names"]]
    assert names and all(n.startswith("motion_plan_head.") for n in names)
    recorded = json.load(open(os.path.join(fc.split_dir(cache, "train"), fc.MANIFEST)))["checkpoint"]
    assert s2["init_from"]["path"] == recorded["path"] and s2["init_from"]["sha256"] == recorded["sha256"]


def test_test_on_features_matches_the_live_test(infos, cache, features_run, tmp_path):
    from ddeval.data.gt_cache import load_gt_cache
    from ddeval.eval.predictions import load_predictions
    from ddeval.eval.score import score_planning
    from ddeval.metrics.protocols import get_protocol

    feats, live = str(tmp_path / "features.json"), str(tmp_path / "live.json")
    with torch_threads(1):
        run_test(_features(infos, cache), feats, checkpoint=features_run, device="cpu", progress=False)
        run_test(_exp(infos, "model.init_from=none"), live, checkpoint=features_run, device="cpu", progress=False)
    a, b = (json.load(open(p)) for p in (feats, live))
    assert a["meta"]["feature_cache"]["split"] == "val" and b["meta"]["feature_cache"] is None
    assert sorted(a["results"]) == sorted(b["results"])
    for token, r in a["results"].items():
        assert set(r) == set(b["results"][token]) >= {"plan", "candidates", "scores", "command", "detection", "map",
                                                     "motion"}
        assert np.allclose(r["plan"], b["results"][token]["plan"], atol=1e-3)
        assert r["detection"] == b["results"][token]["detection"] and r["map"] == b["results"][token]["map"]
    gt, card = load_gt_cache(infos, "val"), get_protocol("sparsedrive")
    a_l2, b_l2 = (score_planning(load_predictions(p), gt, [card])["sparsedrive"].table()["L2"] for p in (feats, live))
    assert np.allclose(a_l2, b_l2, atol=1e-3)


def test_resume_on_features_is_exact(infos, cache, features_run, tmp_path):
    """Resumed from its first checkpoint (the cache moved: data.features_dir may change), the run ends bit-identical,
    the planner's queue and the cached stream's timestamps included."""
    import shutil

    moved, cut = str(tmp_path / "moved"), str(tmp_path / "cut")
    shutil.copytree(cache, moved)
    os.makedirs(cut)
    shutil.copy(ck.WorkDir(features_run).checkpoint(1), cut)
    ck.WorkDir(cut).mark_latest(ck.WorkDir(cut).checkpoint(1), 1)
    with torch_threads(1):
        train(_features(infos, moved, "train.iterations=3"), cut, device="cpu", progress=False, resume=True)
    a = torch.load(ck.WorkDir(features_run).latest(), weights_only=True)["model"]
    b = torch.load(ck.WorkDir(cut).latest(), weights_only=True)["model"]
    tensors = [k for k in a if isinstance(a[k], torch.Tensor)]
    assert len(tensors) > 200 and all(torch.equal(a[k], b[k]) for k in tensors)
    bank = "det_head.instance_bank._extra_state"
    assert torch.equal(a[bank]["cached_timestamp"], b[bank]["cached_timestamp"])
    queue = "motion_plan_head.instance_queue._extra_state"
    assert torch.equal(a[queue]["feature_queue"][-1], b[queue]["feature_queue"][-1])
