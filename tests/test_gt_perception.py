"""The ground-truth-perception track (issue 20): the GT instances decode back to the GT boxes and polylines, the
ids link the same agent across frames, padding is never selected, the noise is reproducible and zero noise is the
clean track, the predictions file marks the track and compare never ranks it with camera rows."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
from engine_utils import ROOT, torch_threads

from ddeval.config import ConfigError, load_config
from ddeval.data.perception_noise import PerceptionNoise, noise_rng, perturb_boxes, perturb_polylines
from ddeval.engine.loaders import build_source
from ddeval.engine.train import train
from ddeval.errors import InputError
from ddeval.eval.compare import compare
from ddeval.eval.data_ref import perception_track
from ddeval_plugins.motion_planning.gt_perception import CONFIDENT_LOGIT
from ddeval_plugins.motion_planning.head import selected_key_mask
from ddeval_plugins.sparse_perception.box3d import decode_box

SD = os.path.join(ROOT, "configs", "tiny_stage2_sparsedrive_ego.py")
DD = os.path.join(ROOT, "configs", "tiny_stage2_diffusiondrive_ego.py")
#: tiny_stage1_mini's perception reduced (as tests/test_diffusion_features.py), generated anchors, the GT track.
SMALL = ["model.embed_dims=32", "model.det_encoder_dims=(16,4,4,8)", "model.num_det_anchors=24",
         "model.num_det_temp_instances=12", "model.det_num_output=24", "model.num_map_anchors=6",
         "model.det_anchors=None", "model.map_anchors=None", "model.motion_anchors=None", "model.plan_anchors=None",
         "model.ego_feature_map_scale=(2,6)", "model.num_det=12", "model.num_map=4", "data.input_size=(176,64)",
         "data.batch_size=2", "train.warmup_iters=1", "train.log_interval=1", "train.checkpoint_interval=2",
         "model.init_from=none", "data.loader=gt_perception"]


def _exp(config: str, infos: str, *extra: str):
    return load_config(config, SMALL + [f"data.infos_dir={infos}", *extra])


def _boxes(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    boxes = np.concatenate([rng.uniform(-40, 40, (n, 3)), rng.uniform(1, 5, (n, 3)), rng.uniform(-3, 3, (n, 1)),
                            rng.normal(0, 3, (n, 2))], axis=1)
    return boxes, rng.integers(0, 10, n), np.arange(100, 100 + n)


# ------------------------------------------------------------------------------------------------ the noise
def test_zero_noise_is_the_clean_track_and_draws_nothing():
    boxes, labels, ids = _boxes(30)
    rng = np.random.default_rng(5)
    out, lab, oid, idx = perturb_boxes(boxes, labels, ids, PerceptionNoise(seed=3), rng, 55.0)
    order = np.argsort(np.hypot(boxes[:, 0], boxes[:, 1]))
    assert np.array_equal(out, boxes[order]) and np.array_equal(idx, order)
    assert np.array_equal(lab, labels[order]) and np.array_equal(oid, ids[order])
    pts = np.random.default_rng(1).normal(0, 10, (7, 20, 2)).astype(np.float32)
    kept, _, index = perturb_polylines(pts, np.zeros(7, np.int64), PerceptionNoise(), rng)
    assert np.array_equal(kept, pts) and np.array_equal(index, np.arange(7))
    assert rng.random() == np.random.default_rng(5).random()  # nothing was drawn


def test_noise_is_reproducible_for_a_seed_and_has_its_size():
    boxes, labels, ids = _boxes(4000)
    noise = PerceptionNoise(position_m=0.5, yaw_rad=0.1, miss_rate=0.2, false_positive_rate=0.1, seed=7)
    a = perturb_boxes(boxes, labels, ids, noise, noise_rng(noise, 3, 11), 55.0)
    b = perturb_boxes(boxes, labels, ids, noise, noise_rng(noise, 3, 11), 55.0)
    c = perturb_boxes(boxes, labels, ids, noise, noise_rng(PerceptionNoise(position_m=0.5, seed=8), 3, 11), 55.0)
    assert all(np.array_equal(x, y) for x, y in zip(a, b)) and not np.array_equal(a[0][:, 0], c[0][:, 0])
    out, _, oid, idx = a
    real = idx >= 0
    assert abs(real.sum() / 4000 - 0.8) < 0.03  # miss rate 0.2
    assert abs((~real).sum() / 4000 - 0.1) < 0.02 and np.all(oid[~real] == -1)  # false positives, no id
    assert np.all(np.hypot(out[~real, 0], out[~real, 1]) <= 55.0)
    assert np.array_equal(oid[real], ids[idx[real]])
    dx = out[real, :2] - boxes[idx[real], :2]
    assert abs(dx.std() - 0.5) < 0.03 and np.array_equal(out[real, 3:6], boxes[idx[real], 3:6])


def test_map_noise_moves_points_and_drops_polylines():
    pts = np.zeros((2000, 20, 2), np.float32)
    noise = PerceptionNoise(map_point_m=0.3, map_drop_rate=0.5)
    kept, labels, index = perturb_polylines(pts, np.ones(2000, np.int64), noise, noise_rng(noise, 0, 0))
    assert abs(len(kept) / 2000 - 0.5) < 0.05 and len(labels) == len(index) == len(kept)
    assert abs(kept.std() - 0.3) < 0.01


def test_bad_noise_settings_are_one_clear_error(infos):
    with pytest.raises(ConfigError, match="miss_rate: expected a value in"):
        _exp(SD, infos, "data.perception_noise.miss_rate=1.5")
    with pytest.raises(ConfigError, match="perception_noise: expected all zero unless loader is 'gt_perception'"):
        _exp(SD, infos, "data.loader=images", "data.perception_noise.position_m=1.0")


# ------------------------------------------------------------------------------------------------ the instances
@pytest.fixture(scope="module")
def model_and_source(infos):
    with torch_threads(1):
        torch.manual_seed(0)
        exp = _exp(SD, infos)
        model = exp.model.build()
        model.use_ground_truth_perception()
        source = build_source(exp.data, "val", train=False)
    return model.eval(), source


def _batch(source, *indices):
    return source.collate([source.dataset[i] for i in indices])


def test_gt_instances_decode_back_to_the_gt_boxes_and_polylines(model_and_source):
    model, source = model_and_source
    batch = _batch(source, 0, 5)
    det, mp = model.gt_perception.heads(batch, model.det_head, model.map_head)
    for i in range(2):
        gt = batch["gt_bboxes_3d"][i][batch["percept_gt_index"][i]]
        n = len(gt)
        assert 0 < n <= 24 and det.valid[i].sum() == n
        decoded = decode_box(det.prediction[-1][i, :n])
        assert torch.allclose(decoded[:, :9], gt, atol=1e-5) and torch.all(decoded[:, 9] == 0)
        assert torch.equal(det.classification[-1][i, :n].argmax(-1), batch["gt_labels_3d"][i][
            batch["percept_gt_index"][i]])
        assert torch.equal(det.instance_id[i, :n], batch["instance_ids"][i][batch["percept_gt_index"][i]])
        assert torch.all(det.instance_id[i, n:] == -1) and torch.all(det.instance_feature[i, n:] == 0)
        k = len(batch["gt_map_pts"][i])
        assert mp.valid[i].sum() == min(k, 6)
        assert torch.equal(mp.prediction[-1][i, :min(k, 6)].reshape(-1, 20, 2), batch["gt_map_pts"][i][:6])
    # the det head's own decoder gives the GT boxes first, the padding after, far below any threshold
    res = model.det_head.decode(det)[0]
    n = int(det.valid[0].sum())
    assert torch.all(res["scores_3d"][:n] > 0.99) and torch.all(res["scores_3d"][n:] < 1e-4)


def test_the_gt_encoders_parameter_count_is_the_documented_one():
    from ddeval_plugins.motion_planning.gt_perception import GTPerception

    d = 64  # the tiny configs' D (docs/gt_perception.md)
    mlp = lambda s: s * d + d + d * d + d + 2 * d  # noqa: E731  Linear(s, D), Linear(D, D), LayerNorm(D)
    assert sum(p.numel() for p in GTPerception(10, 3, 20, d).parameters()) == 10 * d + mlp(11) + 3 * d + mlp(40)
    assert 10 * d + mlp(11) + 3 * d + mlp(40) == 12_800


def test_padding_is_never_selected():
    conf = torch.tensor([[0.9, 0.1, 0.8, 0.0, 0.7, 0.95]])
    valid = torch.tensor([[True, False, True, False, True, False]])
    conf = torch.where(valid, conf, torch.tensor(0.0))  # the GT track: padding has the lowest confidence
    mask = selected_key_mask(valid, conf, 4, extra=1)
    assert mask.tolist() == [[False, False, False, True, False]]  # 3 real of the top 4, then the ego
    assert selected_key_mask(torch.zeros(1, 6, dtype=torch.bool), conf, 4).tolist() == [[False] * 4]
    assert selected_key_mask(None, conf, 4) is None
    # sigmoid of the padding logit is below the rescoring threshold (0.5) and the queue's tracking threshold (0.2)
    assert torch.sigmoid(torch.tensor(-CONFIDENT_LOGIT)) < 1e-4


def test_ids_link_the_same_agent_across_frames(model_and_source):
    model, source = model_and_source
    model.reset()
    first, second = _batch(source, 0), _batch(source, 1)
    with torch.no_grad():
        model(first)
        model(second)
    queue = model.motion_plan_head.instance_queue
    det, _ = model.gt_perception.heads(second, model.det_head, model.map_head)
    ids = det.instance_id[0]
    shared = torch.isin(ids, first["percept_ids"][0]) & (ids >= 0)
    assert shared.any()
    assert torch.all(queue.period[0][shared] == 2) and torch.all(queue.period[0][~shared] == 1)


def test_a_model_that_is_not_switched_refuses_gt_batches(infos, model_and_source):
    _, source = model_and_source
    with torch_threads(1):
        model = _exp(SD, infos).model.build().eval()
    with pytest.raises(InputError, match="use_ground_truth_perception"):
        model(_batch(source, 0))


# ------------------------------------------------------------------------------------------------ the engine
def test_train_test_score_mark_the_track_and_compare_refuses_to_rank_it(infos, tmp_path):
    from ddeval.engine.test import run_test
    from ddeval.eval.score import score

    noise = ["data.perception_noise.position_m=0.5", "data.perception_noise.miss_rate=0.2"]
    exp = _exp(DD, infos, "train.iterations=2", *noise)
    with torch_threads(1):
        train(exp, str(tmp_path / "w"), progress=False)
        run_test(exp, str(tmp_path / "val.json"), checkpoint=str(tmp_path / "w"), progress=False)
    meta = json.load(open(tmp_path / "val.json"))["meta"]
    assert meta["inputs"]["perception"] == "ground_truth" and meta["inputs"]["image_features"] == "zeros"
    assert meta["inputs"]["perception_noise"]["position_m"] == 0.5
    assert meta["inputs"]["perception_noise"]["miss_rate"] == 0.2
    assert meta["tasks"] == ["planning"]  # its detection / map would be the GT it was given
    state = torch.load(str(tmp_path / "w" / "iter_0000002.pt"), weights_only=True)["model"]
    assert any(k.startswith("gt_perception.") for k in state)
    doc = score(str(tmp_path / "val.json"), infos, protocols=("sparsedrive",), bootstrap=0)
    label = "ground truth (position 0.5 m, miss 0.2, seed 0)"
    assert doc["data"]["perception"] == label == perception_track(meta["inputs"])
    run = {"name": "gt", "protocol": doc["planning"]["sparsedrive"]["protocol"], "data": doc["data"],
           "table": {"L2": [0.1] * 4, "obj_box_col": [0.0] * 4}}
    camera = dict(run, name="cam", data={k: v for k, v in doc["data"].items() if k != "perception"},
                  table={"L2": [0.5] * 4, "obj_box_col": [0.01] * 4})
    md = compare([run, camera], protocol="sparsedrive")
    assert md.splitlines()[0].startswith("Rows on different data")
    assert f"perception: {label}" in md.splitlines()[0]
    assert "**" not in md  # two groups of one row each: nothing is ranked


def test_gt_track_configs_are_their_base_on_the_track():
    """configs/gt_track/*.py: each is its stage-2 base config with only the track's settings changed (loader,
    init_from, batch, the training recipe, and for `_ego` the two CAN-bus inputs), so a row's change is the track."""
    import dataclasses
    import glob

    from ddeval_plugins.motion_planning.configs import GT_TRACK_TRAIN

    bases = {"sparsedrive": "tiny_stage2_sparsedrive", "diffusiondrive": "tiny_stage2_diffusiondrive",
             "single_layer": "tiny_stage2_diffusiondrive_single", "vanilla_dp": "tiny_stage2_vanilla_dp"}
    paths = sorted(glob.glob(os.path.join(ROOT, "configs", "gt_track", "*.py")))
    assert len(paths) == 9
    for path in paths:
        name = os.path.basename(path)[:-3]
        row = name.replace("_train_noise", "").replace("_ego", "")
        got = load_config(path)
        base = load_config(os.path.join(ROOT, "configs", f"{bases[row]}.py"))
        assert got.name == f"gt_{name}" and got.data.loader == "gt_perception" and got.data.batch_size == 8
        assert {k: getattr(got.train, k) for k in GT_TRACK_TRAIN} == GT_TRACK_TRAIN
        ego = "_ego" in name
        expected_model = dataclasses.replace(base.model, init_from="none", ego_status_embed=ego,
                                             ego_anchor_speed="can_bus" if ego else "predicted")
        assert got.model == expected_model, name
        noisy = name.endswith("_train_noise")
        assert (got.data.perception_noise == PerceptionNoise()) != noisy
        expected_train = dataclasses.replace(base.train, **GT_TRACK_TRAIN)
        assert got.train == expected_train
