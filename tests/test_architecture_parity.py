"""Architecture parity with the released models: the reference-size configs build models whose tensors match the
state-dict manifests of SparseDrive-S (tests/data/reference_checkpoints/*.json, built from the reference code) one to
one, with the same parameter counts per top-level module; a state dict made from each manifest (random tensors of
its shapes, mmcv layout) converts, loads strictly and keeps every value. DiffusionDrive's manifest: how much of it
the SparseDrive stage-2 model already holds (its own head is not built here).

Stage 2 is `configs/sparsedrive_small_stage2.py` (when absent, its reference settings from the plugin's dataclass).
No forward pass is run; building each model takes a few seconds."""
from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from collections import Counter, OrderedDict
from pathlib import Path

import pytest
import torch

from ddeval.config import load_config
from ddeval.engine import checkpoint as ck
from ddeval.engine.convert_checkpoint import SPARSEDRIVE, Layout, build_for_conversion, convert, match_keys

ROOT = Path(__file__).resolve().parents[1]
MANIFESTS = ROOT / "tests" / "data" / "reference_checkpoints"
STAGE1 = ROOT / "configs" / "sparsedrive_small_stage1.py"
STAGE2 = ROOT / "configs" / "sparsedrive_small_stage2.py"
FIX_SCALE = "head.det_head.instance_bank.anchor_handler.fix_scale"
KPS_FIX_SCALE = [f"head.det_head.layers.{i}.kps_generator.fix_scale" for i in (0, 7, 14, 21, 28, 35)]
TOP = {"img_backbone": "backbone", "img_neck": "neck", "head.det_head": "det_head", "head.map_head": "map_head",
       "depth_branch": "depth_net", "head.motion_plan_head": "motion_plan_head"}



def _manifest(name: str) -> dict:
    return json.loads((MANIFESTS / f"{name}.json").read_text())


def _shapes(manifest: dict) -> "OrderedDict[str, tuple]":
    both = {**manifest["params"], **manifest["buffers"]}
    return OrderedDict((k, tuple(both[k])) for k in manifest["state_dict_key_order"])


def _stage2_config():
    if STAGE2.is_file():
        return load_config(str(STAGE2))
    from ddeval.experiment import Experiment
    from ddeval_plugins.motion_planning.configs import SparseDriveConfig

    base = load_config(str(STAGE1)).model
    return Experiment(name="sparsedrive_small_stage2", model=SparseDriveConfig(
        depth=base.depth, embed_dims=base.embed_dims, num_decoder=base.num_decoder,
        num_det_anchors=base.num_det_anchors, num_det_temp_instances=base.num_det_temp_instances,
        num_map_anchors=base.num_map_anchors, num_map_temp_instances=33))


@pytest.fixture(scope="module")
def stage1():
    return build_for_conversion(load_config(str(STAGE1)).model)


@pytest.fixture(scope="module")
def stage2():
    return build_for_conversion(_stage2_config().model)


def _top(ref_key: str) -> str:
    return next(t for t in sorted(TOP, key=len, reverse=True) if ref_key.startswith(t + "."))


def _check_parity(model: torch.nn.Module, manifest: dict, tops: tuple) -> dict:
    """Asserts the one-to-one match and the per-module counts; returns {top: (manifest params, ours)}."""
    shapes = _shapes(manifest)
    m = match_keys(shapes, model.state_dict(), SPARSEDRIVE)
    assert (m.unmatched, m.unfilled, m.mis_shaped, m.collisions) == ([], [], [], [])
    assert m.dropped == [FIX_SCALE] and len(m.mapping) == len(shapes) - 1
    assert all(k.endswith("._extra_state") for k in m.runtime)
    # tensors and parameters per top-level module: the reference's key-point constants (frozen parameters there,
    # buffers here: 6 x (7, 3)) and the dropped (1, 3) constant are the only differences, all in det_head
    params = dict(model.named_parameters())
    assert set(manifest["by_top_module"]) == set(tops)
    counts = {}
    for top in tops:
        ref_keys = [k for k in shapes if _top(k) == top]
        ours = [k for k, v in model.state_dict().items() if k.startswith(TOP[top] + ".") and
                isinstance(v, torch.Tensor)]
        assert len(ours) == len(ref_keys) - (top == "head.det_head"), top
        n_ours = sum(p.numel() for k, p in params.items() if k.startswith(TOP[top] + "."))
        trainable = sum(p.numel() for k, p in params.items() if k.startswith(TOP[top] + ".") and p.requires_grad)
        as_buffers = [k for k in manifest["params"] if _top(k) == top and SPARSEDRIVE.model_key(k) not in params]
        assert sorted(as_buffers) == (sorted(KPS_FIX_SCALE + [FIX_SCALE]) if top == "head.det_head" else []), top
        assert n_ours + sum(math.prod(manifest["params"][k]) for k in as_buffers) == manifest["by_top_module"][top]
        assert trainable == manifest["by_top_module_trainable"][top], top
        counts[top] = (manifest["by_top_module"][top], n_ours)
    # every tensor is owned by a module of the same torch.nn class; only the attention implementations and the
    # key-point generator are other classes here (same tensors)
    modules = dict(model.named_modules())
    renamed = Counter()
    for ref_key, ours in m.mapping.items():
        ref_type = manifest["module_types"][ref_key.rsplit(".", 1)[0]]
        our_type = type(modules[ours.rsplit(".", 1)[0]]).__name__
        if ref_type != our_type:
            renamed[(ref_type, our_type)] += 1
    assert set(renamed) <= {("FlashMHA", "_PackedAttention"), ("MultiheadAttention", "_PackedAttention"),
                            ("NonDynamicallyQuantizableLinear", "Linear"),
                            ("SparseBox3DKeyPointsGenerator", "BoxKeyPointsGenerator")}
    return counts


def test_stage1_config_matches_the_released_stage1_tensors(stage1):
    manifest = _manifest("sparsedrive_small_stage1")
    counts = _check_parity(stage1, manifest, ("img_backbone", "img_neck", "head.det_head", "head.map_head",
                                              "depth_branch"))
    assert counts == {"img_backbone": (23_508_032, 23_508_032), "img_neck": (3_344_384, 3_344_384),
                      "head.det_head": (21_303_045, 21_302_916), "head.map_head": (27_519_650, 27_519_650),
                      "depth_branch": (771, 771)}
    assert stage1.num_parameters()["total"] == manifest["total_params"] - 129 == 75_675_753
    assert len(_shapes(manifest)) == 1179


def test_stage2_config_matches_the_released_stage2_tensors(stage2):
    manifest = _manifest("sparsedrive_small_stage2")
    counts = _check_parity(stage2, manifest, ("img_backbone", "img_neck", "head.det_head", "head.map_head",
                                              "head.motion_plan_head", "depth_branch"))
    assert counts["head.motion_plan_head"] == (10_466_483, 10_466_483)
    assert stage2.num_parameters()["total"] == manifest["total_params"] - 129 == 86_142_236
    assert len(_shapes(manifest)) == 1324


@pytest.fixture
def ram_dir(tmp_path):
    """A folder in memory (/dev/shm) when there is one: the two 300-350 MB files per case are written and fsync'ed
    there without waiting for a disk."""
    if not os.path.isdir("/dev/shm") or shutil.disk_usage("/dev/shm").free < 2 << 30:
        yield tmp_path
        return
    path = tempfile.mkdtemp(prefix="ddeval_parity_", dir="/dev/shm")
    try:
        yield Path(path)
    finally:
        shutil.rmtree(path, ignore_errors=True)


def _random_mmcv(manifest: dict, path: Path, seed: int) -> "OrderedDict[str, torch.Tensor]":
    g = torch.Generator().manual_seed(seed)
    state = OrderedDict()
    for key, shape in _shapes(manifest).items():
        state[key] = (torch.randint(0, 10_000, shape, generator=g) if key.endswith("num_batches_tracked")
                      else torch.randn(shape, generator=g))
    torch.save({"meta": {"mmcv_version": "1.7.1", "config": "# the reference config text", "epoch": 100},
                "state_dict": state}, str(path))
    return state


@pytest.mark.parametrize("name, config", [("sparsedrive_small_stage1", "stage1"),
                                          ("sparsedrive_small_stage2", "stage2")])
def test_a_manifest_state_dict_converts_loads_strictly_and_keeps_its_values(ram_dir, request, name, config):
    manifest = _manifest(name)
    tmp_path = ram_dir
    src = tmp_path / f"{name}.pth"
    state = _random_mmcv(manifest, src, seed=len(name))
    config_path = str(STAGE1) if config == "stage1" else str(STAGE2)
    if config == "stage2" and not STAGE2.is_file():
        pytest.skip("configs/sparsedrive_small_stage2.py not written yet (the dataclass case is covered above)")
    out = tmp_path / "out.pt"
    summary = convert("sparsedrive", str(src), config_path, str(out))
    assert (summary["mapped"], summary["reference_tensors"], summary["dropped"]) == \
        (len(state) - 1, len(state), [FIX_SCALE])
    src.unlink()
    obj = ck.load_checkpoint(str(out))
    converted = ck.model_state_from(obj, str(out))
    model = request.getfixturevalue(config)
    ck.load_model_strict(model, converted, str(out))  # what `ddeval test` does with it
    loaded = model.state_dict()
    for ref_key, value in state.items():
        if ref_key == FIX_SCALE:
            continue
        ours = SPARSEDRIVE.model_key(ref_key)
        assert torch.equal(converted[ours], value) and torch.equal(loaded[ours], value), ref_key


def test_diffusiondrive_manifest_shares_the_perception_and_part_of_the_head(stage2):
    """DiffusionDrive-S stage 2: the perception (1,178 tensors) and 29 head tensors (instance queue, anchor
    encoders, anchors, fc_before / fc_after) map as they are; its `interact_layers` are SparseDrive's `layers` 0-20
    under another name (100 tensors, same shapes and classes); `diff_layers`, `time_mlp`, `plan_pos_encoder` are
    its own, and SparseDrive's refinement (`layers.21`, 16 tensors) has no counterpart."""
    manifest = _manifest("diffusiondrive_small_stage2")
    shapes = _shapes(manifest)
    own = stage2.state_dict()
    m = match_keys(shapes, own, SPARSEDRIVE)
    assert (len(shapes), len(m.mapping), m.dropped, m.mis_shaped) == (1434, 1207, [FIX_SCALE], [])
    head = [k for k in m.mapping if k.startswith("head.motion_plan_head.")]
    assert len(head) == 29 and Counter(k.split(".")[2] for k in head) == {
        "instance_queue": 13, "motion_anchor_encoder": 6, "plan_anchor_encoder": 6, "motion_anchor": 1,
        "plan_anchor": 1, "fc_before": 1, "fc_after": 1}
    assert Counter(k.split(".")[2] for k in m.unmatched) == {"diff_layers": 116, "interact_layers": 100,
                                                             "plan_pos_encoder": 6, "time_mlp": 4}
    assert len(m.unfilled) == 116 and all(k.startswith("motion_plan_head.layers.") for k in m.unfilled)
    renamed = Layout("diffusiondrive-shared", (("head.motion_plan_head.interact_layers.",
                                                "motion_plan_head.layers."),) + SPARSEDRIVE.prefixes,
                     SPARSEDRIVE.dropped)
    r = match_keys(shapes, own, renamed)
    assert (len(r.mapping), len(r.mis_shaped)) == (1307, 0)
    assert sorted({k.split(".")[2] for k in r.unfilled}) == ["21"] and len(r.unfilled) == 16
    types = manifest["module_types"]
    ref2 = _manifest("sparsedrive_small_stage2")["module_types"]
    assert all(types[k.rsplit(".", 1)[0]] == ref2[k.rsplit(".", 1)[0].replace("interact_layers", "layers")]
               for k in r.mapping if ".interact_layers." in k)
    shared_params = sum(math.prod(manifest["params"][k]) for k in m.mapping if k in manifest["params"])
    assert shared_params == 77_384_554  # of DiffusionDrive's 92,043,562
