"""ddeval convert-checkpoint on the tiny models (the reference-size models: tests/test_architecture_parity.py): a
SparseDrive-layout file made from a tiny model's tensors converts, loads into `ddeval test`'s model strictly and
keeps every value; every kind of difference is one InputError listing them; pickled code never runs."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import types
from collections import OrderedDict

import numpy as np
import pytest
import torch

from ddeval.cli import main
from ddeval.config import load_config
from ddeval.engine import checkpoint as ck
from ddeval.engine.convert_checkpoint import (SPARSEDRIVE, WEIGHTS_FORMAT, Unconstructed, convert, match_keys,
                                              read_reference)
from ddeval.engine.inference import build_model
from ddeval.errors import InputError
from ddeval.fileio import sha256_file
from test_architecture_parity import ram_dir  # noqa: F401  (fixture: a folder in /dev/shm for the 300 MB files)
from test_tools import _tool

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY1 = os.path.join(ROOT, "configs", "tiny_stage1.py")
TINY2 = os.path.join(ROOT, "configs", "tiny_stage2.py")
FIX_SCALE = "head.det_head.instance_bank.anchor_handler.fix_scale"


def _reference_state(config: str, seed: int = 0) -> "OrderedDict[str, torch.Tensor]":
    """The tensors of the config's model under SparseDrive's names, random values (int64 counters stay integer),
    plus the instance bank's key-point constant the reference holds."""
    torch.manual_seed(seed)
    own = load_config(config).model.build().state_dict()
    out: "OrderedDict[str, torch.Tensor]" = OrderedDict()
    for key, value in own.items():
        if isinstance(value, torch.Tensor):
            ref = SPARSEDRIVE.reference_key(key)
            assert ref is not None, key
            out[ref] = torch.randn(value.shape) if value.is_floating_point() else torch.randint(0, 99, value.shape)
    out[FIX_SCALE] = torch.zeros(1, 3)
    return out


def _save_mmcv(path, state, meta=None) -> str:
    torch.save({"meta": meta if meta is not None else {"mmcv_version": "1.7.1", "epoch": 10, "CLASSES": ("car",)},
                "state_dict": state, "optimizer": {"state": {}, "param_groups": []}}, str(path))
    return str(path)


@pytest.fixture(scope="module")
def stage2_ref():
    return _reference_state(TINY2)


def _cli(*argv: str) -> int:
    return main(["--quiet", "convert-checkpoint", "--from", "sparsedrive", *argv])


def test_stage2_converts_loads_into_ddeval_test_and_keeps_every_value(tmp_path, stage2_ref, capsys):
    src = _save_mmcv(tmp_path / "ref.pth", stage2_ref)
    out = str(tmp_path / "out.pt")
    assert _cli(src, "--config", TINY2, "--out", out) == 0
    line = capsys.readouterr().out
    n = len(stage2_ref)
    assert f"from {n - 1} of {n} reference tensors (1 dropped: {FIX_SCALE}; 3 run-time states" in line
    obj = ck.load_checkpoint(out)
    assert obj["format"] == WEIGHTS_FORMAT and obj["format_version"] == 1
    prov = json.loads(obj["converted_from"])
    assert prov["sha256"] == sha256_file(src) and prov["mapped"] == n - 1 and prov["dropped"] == [FIX_SCALE]
    assert prov["read_with"] == "torch.load(weights_only=True)" and prov["not_constructed"] == []
    assert prov["runtime_state_from_fresh_model"] == ["det_head.instance_bank._extra_state",
                                                      "map_head.instance_bank._extra_state",
                                                      "motion_plan_head.instance_queue._extra_state"]
    assert prov["meta"] == {"mmcv_version": "1.7.1", "epoch": 10, "CLASSES": ["car"]}
    assert json.loads(obj["config"])["model"]["__class__"].endswith(":SparseDriveConfig")
    # what `ddeval test --checkpoint OUT.pt` does: build from the config, load strictly, record the file's sha256
    info = build_model(load_config(TINY2), out, torch.device("cpu"))
    assert info["sha256"] == sha256_file(out) and info["iteration"] is None
    state = info["model"].state_dict()
    for ref_key, value in stage2_ref.items():
        if ref_key != FIX_SCALE:
            assert torch.equal(state[SPARSEDRIVE.model_key(ref_key)], value), ref_key
    # a weights file is not a training checkpoint: resume refuses it with a message, not a KeyError
    with pytest.raises(InputError, match="format 'ddeval.checkpoint'"):
        ck.check_format(obj, out)


def test_stage1_checkpoint_converts_for_stage1_and_is_refused_by_stage2(tmp_path, capsys):
    ref1 = _reference_state(TINY1, seed=1)
    src = _save_mmcv(tmp_path / "s1.pth", ref1)
    assert _cli(src, "--config", TINY1, "--out", str(tmp_path / "s1.pt")) == 0
    capsys.readouterr()
    assert _cli(src, "--config", TINY2, "--out", str(tmp_path / "s2.pt")) == 2
    err = capsys.readouterr().err
    n_head = sum(1 for k, v in load_config(TINY2).model.build().state_dict().items()
                 if k.startswith("motion_plan_head.") and isinstance(v, torch.Tensor))
    assert len(err.strip().splitlines()) == 1 and f"unfilled model keys ({n_head}): motion_plan_head." in err
    assert "unmatched reference keys (0): none" in err and "shape mismatches (0)" in err
    assert "give the result to the stage 2 config's model.init_from" in err
    assert not os.path.exists(tmp_path / "s2.pt")


def test_stage2_checkpoint_refused_by_stage1_config_lists_the_head(tmp_path, stage2_ref, capsys):
    src = _save_mmcv(tmp_path / "s2.pth", stage2_ref)
    assert _cli(src, "--config", TINY1, "--out", str(tmp_path / "x.pt")) == 2
    err = capsys.readouterr().err
    n_head = sum(1 for k in stage2_ref if k.startswith("head.motion_plan_head."))
    assert f"unmatched reference keys ({n_head}): head.motion_plan_head." in err
    assert "the checkpoint is a stage 2 model" in err and "convert it with a stage 2 config" in err


def test_every_difference_is_listed_in_one_error(tmp_path, stage2_ref):
    bad = OrderedDict(stage2_ref)
    bad["head.det_head.layers.0.weight"] = torch.zeros(3)  # no such model key
    del bad["img_neck.fpn_convs.0.conv.weight"]  # a model key left unfilled
    bad["depth_branch.depth_layers.0.weight"] = torch.zeros(1, 7, 1, 1)  # wrong shape
    bad["img_backbone.bn1.num_batches_tracked"] = torch.tensor(1.5)  # a float for an integer counter
    with pytest.raises(InputError) as info:
        convert("sparsedrive", _save_mmcv(tmp_path / "bad.pth", bad), TINY2, str(tmp_path / "o.pt"))
    text = str(info.value)
    model = load_config(TINY2).model.build().state_dict()
    want = list(model["depth_net.depth_layers.0.weight"].shape)
    assert "unmatched reference keys (1): head.det_head.layers.0.weight" in text
    assert "unfilled model keys (1): neck.fpn_convs.0.conv.weight" in text
    assert (f"shape mismatches (1): depth_branch.depth_layers.0.weight [1, 7, 1, 1] vs "
            f"depth_net.depth_layers.0.weight {want}") in text
    assert "float vs integer (1): img_backbone.bn1.num_batches_tracked torch.float32 vs " \
           "backbone.bn1.num_batches_tracked torch.int64" in text
    assert not os.path.exists(tmp_path / "o.pt")


def test_long_lists_are_cut_with_counts_per_module():
    ref = {f"head.motion_plan_head.layers.{i}.weight": (4,) for i in range(25)}
    m = match_keys(ref, {}, SPARSEDRIVE)
    from ddeval.engine.convert_checkpoint import _listing

    text = _listing(m.unmatched)
    assert text.count("head.motion_plan_head.layers.") == 10 and text.endswith("15 more under head.motion_plan_head")


def test_fp16_tensors_are_cast_exactly_and_module_prefix_is_stripped(tmp_path, stage2_ref):
    half = OrderedDict(("module." + k, v.half() if v.is_floating_point() else v) for k, v in stage2_ref.items())
    out = str(tmp_path / "o.pt")
    convert("sparsedrive", _save_mmcv(tmp_path / "h.pth", half), TINY2, out)
    state = ck.model_state_from(ck.load_checkpoint(out), out)
    key = "img_neck.fpn_convs.0.conv.weight"
    ours = state[SPARSEDRIVE.model_key(key)]
    assert ours.dtype == torch.float32 and torch.equal(ours, stage2_ref[key].half().float())


def test_existing_out_is_kept_without_overwrite(tmp_path, stage2_ref, capsys):
    src = _save_mmcv(tmp_path / "ref.pth", stage2_ref)
    out = tmp_path / "out.pt"
    out.write_bytes(b"previous")
    assert _cli(src, "--config", TINY2, "--out", str(out)) == 2
    assert "already exists; pass --overwrite" in capsys.readouterr().err and out.read_bytes() == b"previous"
    assert _cli(src, "--config", TINY2, "--out", str(out), "--overwrite") == 0
    assert ck.load_checkpoint(str(out))["format"] == WEIGHTS_FORMAT


class _Payload:
    """Unpickling it runs a command (in an unrestricted reader)."""

    def __init__(self, argv):
        self.argv = argv

    def __reduce__(self):
        return subprocess.check_call, (self.argv,)


class _OsPayload(_Payload):
    def __reduce__(self):
        return os.system, (" ".join(self.argv),)


def _with_fake_mmcv_object():
    """An object whose class lives in a module that exists only while it is pickled (as mmcv's would)."""
    mod = types.ModuleType("fake_mmcv_config")

    class ConfigDict(dict):
        pass

    ConfigDict.__module__, ConfigDict.__qualname__ = mod.__name__, "ConfigDict"
    mod.ConfigDict = ConfigDict
    return mod, ConfigDict(lr=1e-4)


def test_meta_objects_weights_only_refuses_are_read_without_running_code(tmp_path, stage2_ref):
    marker = tmp_path / "ran"
    mod, cfg = _with_fake_mmcv_object()
    sys.modules[mod.__name__] = mod
    try:
        meta = {"mmcv_version": "1.7.1", "best": np.float64(0.25), "config": cfg,
                "hook": _Payload(["touch", str(marker)]), "classes": {"car", "truck"}}
        src = _save_mmcv(tmp_path / "meta.pth", stage2_ref, meta)
    finally:
        del sys.modules[mod.__name__]
    with pytest.raises(Exception):  # plain weights_only refuses it
        torch.load(src, weights_only=True)
    read = read_reference(src)
    assert not marker.exists()
    assert read.read_with.startswith("restricted unpickler")
    assert read.not_constructed == sorted(["subprocess.check_call", "fake_mmcv_config.ConfigDict",
                                           f"{np.float64(0).__reduce__()[0].__module__}.scalar", "numpy.dtype"])
    assert isinstance(read.meta["hook"], Unconstructed) and read.meta["hook"].args == (["touch", str(marker)],)
    assert isinstance(read.meta["config"], Unconstructed) and read.meta["mmcv_version"] == "1.7.1"
    assert read.meta["classes"] == {"car", "truck"}  # protocol 2's __builtin__.set, read as a set
    assert read.state_dict.keys() == stage2_ref.keys()
    assert all(torch.equal(read.state_dict[k], v) for k, v in stage2_ref.items())
    out = str(tmp_path / "o.pt")
    convert("sparsedrive", src, TINY2, out)
    prov = json.loads(ck.load_checkpoint(out)["converted_from"])
    assert "subprocess.check_call" in prov["not_constructed"] and not marker.exists()
    assert prov["meta"]["hook"] == "<subprocess.check_call, not constructed>"


def test_blocked_modules_and_objects_in_the_state_dict_are_refused(tmp_path, stage2_ref):
    marker = tmp_path / "ran"
    src = _save_mmcv(tmp_path / "os.pth", stage2_ref, {"x": _OsPayload(["touch", str(marker)])})
    with pytest.raises(InputError, match="a file torch cannot read safely"):
        read_reference(src)
    bad = OrderedDict(stage2_ref)
    bad["img_neck.extra"] = _Payload(["touch", str(marker)])
    with pytest.raises(InputError, match="1 entries that are not tensors: img_neck.extra"):
        read_reference(_save_mmcv(tmp_path / "sd.pth", bad))
    assert not marker.exists()


def test_not_a_checkpoint_is_one_line(tmp_path, capsys):
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a torch file")
    assert _cli(str(junk), "--config", TINY2, "--out", str(tmp_path / "o.pt")) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "expected a torch checkpoint (mmcv layout)" in err
    torch.save({"weights": [1, 2]}, str(junk))
    assert _cli(str(junk), "--config", TINY2, "--out", str(tmp_path / "o.pt")) == 2
    assert "expected {'state_dict': {...}, 'meta': ...}" in capsys.readouterr().err


def test_tools_wrapper_defaults_to_sparsedrive(tmp_path, stage2_ref):
    src = _save_mmcv(tmp_path / "ref.pth", stage2_ref)
    out = str(tmp_path / "o.pt")
    proc = _tool("convert_checkpoint.py", src, "--config", TINY2, "--out", out)  # as python runs it, in this process
    assert proc.stdout.startswith(f"wrote {out}: SparseDrivePlanner ")
    assert ck.load_checkpoint(out)["format"] == WEIGHTS_FORMAT


def test_converted_stage1_is_a_model_init_from_for_stage2(tmp_path):
    ref1 = _reference_state(TINY1, seed=2)
    out = str(tmp_path / "s1.pt")
    convert("sparsedrive", _save_mmcv(tmp_path / "s1.pth", ref1), TINY1, out)
    model = load_config(TINY2).model.build()
    info = ck.load_init_weights(model, out)
    head = sorted(k for k, v in model.state_dict().items()
                  if k.startswith("motion_plan_head.") and isinstance(v, torch.Tensor))
    assert info["sha256"] == sha256_file(out) and info["iteration"] is None and info["missing"] == head
    state = model.state_dict()
    assert all(torch.equal(state[SPARSEDRIVE.model_key(k)], v) for k, v in ref1.items() if k != FIX_SCALE)


# ------------------------------------------------------------------------------------------------ DiffusionDrive
TINY_DD = os.path.join(ROOT, "configs", "tiny_stage2_diffusion.py")
DD_CONFIG = os.path.join(ROOT, "configs", "diffusiondrive_small_stage2.py")
DD_MANIFEST = os.path.join(ROOT, "tests", "data", "reference_checkpoints", "diffusiondrive_small_stage2.json")


def test_diffusiondrive_tiny_converts_loads_into_ddeval_test_and_keeps_every_value(tmp_path, capsys):
    ref = _reference_state(TINY_DD, seed=3)
    assert any(".diff_layers." in k for k in ref) and any(".interact_layers." in k for k in ref)
    src = _save_mmcv(tmp_path / "dd.pth", ref)
    out = str(tmp_path / "dd.pt")
    assert main(["--quiet", "convert-checkpoint", "--from", "diffusiondrive", src, "--config", TINY_DD,
                 "--out", out]) == 0
    line = capsys.readouterr().out
    n = len(ref)
    assert line.startswith(f"wrote {out}: DiffusionDrivePlanner ") and f"from {n - 1} of {n} reference" in line
    assert "assumed: head.motion_plan_head.diff_layers.*.weights_fc" in line and "waypoint-major" in line
    prov = json.loads(ck.load_checkpoint(out)["converted_from"])
    assert prov["source"] == "diffusiondrive" and prov["dropped"] == [FIX_SCALE] and len(prov["assumptions"]) == 1
    state = build_model(load_config(TINY_DD), out, torch.device("cpu"))["model"].state_dict()
    assert all(torch.equal(state[SPARSEDRIVE.model_key(k)], v) for k, v in ref.items() if k != FIX_SCALE)


def test_a_sparsedrive_stage2_checkpoint_is_refused_by_the_diffusiondrive_config(tmp_path, stage2_ref):
    with pytest.raises(InputError) as info:
        convert("diffusiondrive", _save_mmcv(tmp_path / "sd.pth", stage2_ref), TINY_DD, str(tmp_path / "o.pt"))
    text = str(info.value)
    assert "--from diffusiondrive" in text and "unmatched reference keys (" in text
    assert "head.motion_plan_head.layers." in text and "motion_plan_head.diff_layers." in text
    assert not os.path.exists(tmp_path / "o.pt")


def test_the_released_diffusiondrive_manifest_converts_loads_strictly_and_keeps_its_values(ram_dir):  # noqa: F811
    """A state dict of the released model's 1,434 keys and shapes (random fp16 values: half the bytes, cast to
    float32 exactly) converts for configs/diffusiondrive_small_stage2.py: 1,433 of 1,434 tensors mapped, the one
    dropped the key-point constant; the output (loaded strictly by `convert`) holds every value. The manifest
    cannot tell whether weights_fc's 30 key points are waypoint- or height-major (the same shape either way)."""
    manifest = json.load(open(DD_MANIFEST))
    both = {**manifest["params"], **manifest["buffers"]}
    g = torch.Generator().manual_seed(7)
    ref: "OrderedDict[str, torch.Tensor]" = OrderedDict()
    for key in manifest["state_dict_key_order"]:
        shape = tuple(both[key])
        ref[key] = (torch.randint(0, 9, shape, generator=g) if key.endswith("num_batches_tracked")
                    else torch.randn(shape, generator=g).half())
    src = _save_mmcv(ram_dir / "dd_small.pth", ref)
    out = str(ram_dir / "dd_small.pt")
    summary = convert("diffusiondrive", src, DD_CONFIG, out)
    assert (summary["mapped"], summary["reference_tensors"], summary["dropped"]) == (1433, 1434, [FIX_SCALE])
    assert summary["model"] == "DiffusionDrivePlanner"
    os.unlink(src)
    # convert() loaded it strictly into the config's model; the file holds exactly that model's tensors
    converted = ck.model_state_from(ck.load_checkpoint(out), out)
    tensors = {k: v for k, v in converted.items() if isinstance(v, torch.Tensor)}
    assert len(tensors) == summary["model_tensors"] == 1433 and summary["parameters"] == 92_043_562 - 129
    for key, value in ref.items():
        if key != FIX_SCALE:
            ours = tensors[SPARSEDRIVE.model_key(key)]
            assert torch.equal(ours, value.to(ours.dtype)), key
