"""DiffusionDrive on cached features (issue #13): `ddeval cache-features` stores every FPN level of every camera and
the camera matrices the trajectory pooler reads; cached planner inputs give the live losses and predictions (same
start noise) up to the float16 maps' effect; a SparseDrive-layout cache is refused; the three tiny DiffusionDrive
configs (cascade, single layer, vanilla diffusion policy) build, validate and train 2 iterations on the cache."""
from __future__ import annotations

import os

import pytest
import torch
from engine_utils import ROOT, cache_splits, torch_threads

from ddeval.config import load_config
from ddeval.data import feature_cache as fc
from ddeval.engine import checkpoint as ck
from ddeval.engine.distributed import DistContext
from ddeval.engine.loaders import build_source, scene_batches
from ddeval.engine.inference import scene_stream
from ddeval.engine.train import train
from ddeval.errors import InputError
from ddeval_plugins.diffusion_planning.losses import diffusion_head_losses

CONFIGS = {name: os.path.join(ROOT, "configs", f"{name}.py") for name in
           ("tiny_stage2_diffusiondrive", "tiny_stage2_diffusiondrive_single", "tiny_stage2_vanilla_dp")}
DD = CONFIGS["tiny_stage2_diffusiondrive"]
#: tiny_stage1_mini's perception reduced as in tests/test_feature_cache.py, generated anchors (no k-means files).
SMALL = ["model.embed_dims=32", "model.det_encoder_dims=(16,4,4,8)", "model.num_det_anchors=24",
         "model.num_det_temp_instances=12", "model.det_num_output=24", "model.num_map_anchors=6",
         "model.det_anchors=None", "model.map_anchors=None", "model.motion_anchors=None", "model.plan_anchors=None",
         "model.ego_feature_map_scale=(2,6)", "model.num_det=12", "model.num_map=4", "data.input_size=(176,64)",
         "data.batch_size=2", "train.deterministic=True", "train.warmup_iters=1", "train.log_interval=1",
         "train.checkpoint_interval=2"]


def _exp(config: str, infos: str, *extra: str):
    return load_config(config, SMALL + [f"data.infos_dir={infos}", *extra])


def _features(config: str, infos: str, cache: str, *extra: str):
    return _exp(config, infos, "data.loader=features", f"data.features_dir={cache}", "model.init_from=None", *extra)


@pytest.fixture(scope="module")
def stage1(tmp_path_factory):
    """A stage-1 checkpoint: the perception of a freshly built (seeded) tiny DiffusionDrive model, bare state dict."""
    path = str(tmp_path_factory.mktemp("dd_stage1") / "s1.pt")
    with torch_threads(1):
        torch.manual_seed(0)
        state = load_config(DD, SMALL).model.build().state_dict()
    torch.save({k: v for k, v in state.items() if not k.startswith("motion_plan_head.")}, path)
    return path


@pytest.fixture(scope="module")
def cache(infos, stage1, tmp_path_factory):
    return cache_splits(_exp(DD, infos), stage1, str(tmp_path_factory.mktemp("dd_cache") / "features"))


def _model(infos, stage1):
    model = _exp(DD, infos).model.build()
    ck.load_init_weights(model, stage1)
    return model.eval()


def _stream(model, source):
    return scene_stream(model, source, scene_batches(source, 1, 0, 1), DistContext(), progress=False)


def _noise(index: int, modes: int = 6) -> torch.Tensor:
    """The start noise of frame `index` (1, modes, 6, 2), normalised units."""
    return torch.randn(1, modes, 6, 2, generator=torch.Generator().manual_seed(100 + index))


def test_the_cache_stores_every_level_and_camera_and_the_camera_matrices(infos, cache):
    opened = fc.open_feature_cache(cache, "val")
    sample = opened.load(0)
    levels = sorted(k for k in sample if k.startswith("feature_map_"))
    assert levels == [f"feature_map_{i}" for i in range(4)]
    assert all(sample[k].dtype == torch.float16 and sample[k].shape[:2] == (6, 32) for k in levels)
    assert sample["projection_mat"].shape == (6, 4, 4) and sample["image_wh"].shape == (6, 2)
    assert sample["projection_mat"].dtype == torch.float32 and "command" in sample
    stored = opened.manifest["key"]["model"]["planner_inputs"]
    assert stored["metas"] == ["T_global", "T_global_inv", "projection_mat", "image_wh"]
    assert stored["feature_levels"] == [[i, [0, 1, 2, 3, 4, 5]] for i in range(4)]


def test_a_cache_of_another_planner_layout_is_refused(infos, stage1, cache):
    """SparseDrive's planner stores one map of CAM_FRONT: its config and a DiffusionDrive cache differ by the stored
    planner inputs, and the difference is named."""
    sparse = _exp(os.path.join(ROOT, "configs", "tiny_stage2_sparsedrive.py"), infos)
    with pytest.raises(InputError, match=r"model\.planner_inputs: \{.*\} -> None.*--overwrite"):
        fc.check_compatible(fc.open_feature_cache(cache, "val"), sparse, _model(infos, stage1))


def test_cached_planner_inputs_give_the_live_losses_and_predictions(infos, stage1, cache):
    """With the same start noise (and training timesteps / dropout from the same seed), the planner's training
    losses and every mode's trajectory and score from the cache equal the live ones up to the float16 maps."""
    model = _model(infos, stage1)
    live_src = build_source(_exp(DD, infos).data, "val", train=False)
    cached_src = build_source(_features(DD, infos, cache).data, "val", train=False)
    with torch.inference_mode(), torch_threads(1):
        live = [model({**b, "plan_noise": _noise(i[0])}).plan for i, b in _stream(model, live_src)]
        cached = [model({**b, "plan_noise": _noise(i[0])}).plan for i, b in _stream(model, cached_src)]
        model.motion_plan_head.train()  # the training pass of the head on eval-mode (frozen) perception
        live_losses, cached_losses = [], []
        for i, batch in _stream(model, live_src):
            torch.manual_seed(i[0])
            out, dp = model.run({**batch, "plan_noise": _noise(i[0])})
            model.det_head.loss(out.det, batch["gt_labels_3d"], batch["gt_bboxes_3d"])  # the Hungarian indices
            live_losses.append(diffusion_head_losses(dp, model.det_head.last_indices, batch)[0])
        for i, batch in _stream(model, cached_src):
            torch.manual_seed(i[0])
            cached_losses.append(model.loss({**batch, "plan_noise": _noise(i[0])}))
    assert len(live) == len(cached) == 10
    for a, b in zip(live, cached):
        assert b.candidates.shape == (1, 6, 6, 2) and torch.allclose(a.candidates, b.candidates, atol=1e-3)
        assert torch.allclose(a.scores, b.scores, atol=1e-3)
    for a, b in zip(live_losses, cached_losses):
        assert sorted(a) == sorted(b)
        assert {"loss_diff_cls_1", "loss_diff_reg_1", "loss_motion_reg_0", "loss_plan_status_0"} <= set(b)
        for k in a:
            assert torch.allclose(a[k], b[k], rtol=1e-3, atol=1e-4), (k, a[k], b[k])


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_tiny_diffusion_configs_train_on_cached_features(infos, cache, tmp_path, name):
    """Each config validates as shipped, shares tiny_stage2_sparsedrive's recipe and stage 1, and trains 2
    iterations on the cache (planner only, finite losses)."""
    shipped = load_config(CONFIGS[name])
    sparse = load_config(os.path.join(ROOT, "configs", "tiny_stage2_sparsedrive.py"))
    assert shipped.model.validate() == [] and shipped.model.init_from == sparse.model.init_from == "work/s1"
    assert (shipped.train.iterations, shipped.train.lr, shipped.data) == (sparse.train.iterations, sparse.train.lr,
                                                                          sparse.data)
    with torch_threads(1):
        result = train(_features(CONFIGS[name], infos, cache, "train.iterations=2"), str(tmp_path / name),
                       device="cpu", progress=False)
    assert result.iterations == 2 and result.checkpoint and result.losses
    assert all(torch.isfinite(torch.tensor(v)) for v in result.losses.values())
    diff = {k for k in result.losses if k.startswith("loss_diff_")}
    cascade = 1 if name.endswith("single") else 2
    cls = set() if name.endswith("vanilla_dp") else {f"loss_diff_cls_{k}" for k in range(cascade)}
    assert diff == cls | {f"loss_diff_reg_{k}" for k in range(cascade)}
