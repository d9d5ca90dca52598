"""The trainval preset (850 real scene names and splits, keyframe totals, logs), --scenes, --no-images, --version:
a two-scene v1.0-trainval run without images loads in the devkit and names its scenes as the devkit's splits do."""
from __future__ import annotations

import json
import os
from collections import defaultdict

import numpy as np
import pytest
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.splits import create_splits_scenes

from ddeval.errors import InputError, OutputExistsError
from ddeval.synthetic.city import LOCATIONS
from ddeval.synthetic.generate import PRESETS, Preset, add_arguments, make_synthetic
from ddeval.synthetic.presets import SCENES_PER_LOG, keyframe_counts
from ddeval.vocab import CAMERAS

PAIR = ("scene-0001", "scene-0003")  # consecutive One North scenes of one log: train and val
SIZE = (320, 180)


def _splits() -> dict:
    return create_splits_scenes(verbose=False)


def test_trainval_preset_has_the_real_scenes_splits_and_sample_counts():
    splits, preset = _splits(), PRESETS["trainval"]
    counts = {name: n for name, _, n in preset.scenes}
    assert preset.version == "v1.0-trainval" and len(counts) == len(preset.scenes) == 850
    assert sorted(counts) == sorted(splits["train"] + splits["val"])
    assert sum(counts.values()) == 34_149 and set(counts.values()) <= {39, 40, 41}
    assert len(splits["val"]) == 150 and sum(counts[n] for n in splits["val"]) == 6_019
    assert len(splits["train"]) == 700 and sum(counts[n] for n in splits["train"]) == 28_130
    mini = {name: (location, n) for name, location, n in PRESETS["mini"].scenes}
    assert all((location, n) == mini[name] for name, location, n in preset.scenes if name in mini)
    assert {location for _, location, _ in preset.scenes} == set(LOCATIONS)


def test_trainval_logs_group_consecutive_scenes_of_one_location():
    preset = PRESETS["trainval"]
    logs = defaultdict(list)
    for k, (name, location, _) in enumerate(preset.scenes):
        log = preset.log_slot(k)
        logs[log.number].append((log.slot, location, name, log.first_scene))
    assert sorted(logs) == list(range(len(logs))) and 60 <= len(logs) <= 90
    for entries in logs.values():
        assert [e[0] for e in entries] == list(range(len(entries))) and len(entries) <= SCENES_PER_LOG
        assert len({e[1] for e in entries}) == 1 and {e[3] for e in entries} == {entries[0][2]}


def test_keyframe_counts_keep_fixed_scenes_and_hit_the_total():
    names = [f"scene-{k:04d}" for k in range(1, 41)]
    counts = keyframe_counts(names, 40 * 40 + 7, {"scene-0001": 39})
    assert sum(counts.values()) == 1607 and counts["scene-0001"] == 39 and set(counts.values()) <= {39, 40, 41}
    with pytest.raises(ValueError):
        keyframe_counts(names, 41 * 40 + 1, {})


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """Two trainval scenes (one train, one val) without images, and the run's summary."""
    root = str(tmp_path_factory.mktemp("trainval") / "pair")
    summary = make_synthetic(root, "trainval", seed=0, image_size=SIZE, workers=2, progress=False, images=False,
                             scenes=list(PAIR))
    return root, summary


def test_two_trainval_scenes_load_in_the_devkit(pair):
    root, summary = pair
    nusc = NuScenes(version="v1.0-trainval", dataroot=root, verbose=False)
    splits = _splits()
    assert sorted(s["name"] for s in nusc.scene) == sorted(PAIR)
    assert PAIR[0] in splits["train"] and PAIR[1] in splits["val"]
    counts = {name: n for name, _, n in PRESETS["trainval"].scenes}
    assert summary["samples_per_split"] == {"train": counts[PAIR[0]], "val": counts[PAIR[1]]}
    assert summary["images"] == 0 and len(nusc.sample) == counts[PAIR[0]] + counts[PAIR[1]]
    assert len(nusc.log) == 1 and nusc.log[0]["location"] == "singapore-onenorth"  # both from one log
    for sample in nusc.sample:
        assert set(sample["data"]) == set(CAMERAS) | {"LIDAR_TOP"}
        for channel in CAMERAS:  # camera records as with images, but no file
            sd = nusc.get("sample_data", sample["data"][channel])
            assert (sd["width"], sd["height"]) == SIZE and sd["filename"].endswith(".jpg")
            assert not os.path.exists(os.path.join(root, sd["filename"]))
        lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        assert os.path.getsize(os.path.join(root, lidar["filename"])) > 0
        _, boxes, _ = nusc.get_sample_data(lidar["token"])
        assert len(boxes) == len(sample["anns"])
    assert not any(os.listdir(os.path.join(root, "samples", channel)) for channel in CAMERAS)
    for name in PAIR:
        assert os.path.isfile(os.path.join(root, "can_bus", f"{name}_pose.json"))
    assert {v["visibility_token"] for v in nusc.sample_annotation} <= {"1", "2", "3", "4"}


def test_a_scene_is_the_same_alone_and_with_others(pair, tmp_path):
    root, _ = pair
    alone = make_synthetic(str(tmp_path / "alone"), "trainval", seed=0, image_size=SIZE, workers=1, progress=False,
                           images=False, scenes=[PAIR[1]])["path"]
    scene = [s for s in _load(root, "scene") if s["name"] == PAIR[1]]
    samples = [s for s in _load(root, "sample") if s["scene_token"] == scene[0]["token"]]
    tokens = {s["token"] for s in samples}
    annotations = [a for a in _load(root, "sample_annotation") if a["sample_token"] in tokens]
    assert _load(alone, "scene") == scene and _load(alone, "sample") == samples
    assert _load(alone, "sample_annotation") == annotations and _load(alone, "log") == _load(root, "log")
    for name in os.listdir(os.path.join(alone, "samples", "LIDAR_TOP")):
        with open(os.path.join(alone, "samples", "LIDAR_TOP", name), "rb") as a, \
                open(os.path.join(root, "samples", "LIDAR_TOP", name), "rb") as b:
            assert a.read() == b.read()


def _load(root: str, table: str, version: str = "v1.0-trainval") -> list:
    with open(os.path.join(root, version, f"{table}.json")) as f:
        return json.load(f)


def test_no_images_changes_only_the_jpegs_and_the_visibility(tmp_path):
    """Without images every other file is the same, byte for byte; visibility comes from a ray panorama."""
    preset = Preset((("scene-0061", "singapore-onenorth", 3),), sweeps=1)
    full = make_synthetic(str(tmp_path / "a"), preset, 0, SIZE, workers=1, progress=False)["path"]
    bare = make_synthetic(str(tmp_path / "b"), preset, 0, SIZE, workers=1, progress=False, images=False)["path"]
    files = {os.path.relpath(os.path.join(d, f), full) for d, _, fs in os.walk(full) for f in fs}
    jpegs = {f for f in files if f.endswith(".jpg")}
    assert len(jpegs) == 3 * len(CAMERAS)
    assert {os.path.relpath(os.path.join(d, f), bare) for d, _, fs in os.walk(bare) for f in fs} == files - jpegs
    for name in files - jpegs - {"synthetic_summary.json", "v1.0-mini/sample_annotation.json"}:
        with open(os.path.join(full, name), "rb") as a, open(os.path.join(bare, name), "rb") as b:
            assert a.read() == b.read(), name
    with_images, without = _load(full, "sample_annotation", "v1.0-mini"), _load(bare, "sample_annotation", "v1.0-mini")
    assert [{**a, "visibility_token": ""} for a in with_images] == [{**a, "visibility_token": ""} for a in without]
    same = np.mean([a["visibility_token"] == b["visibility_token"] for a, b in zip(with_images, without)])
    assert same >= 0.8


def test_version_override_and_atomic_replacement(tmp_path):
    preset = Preset((("scene-0103", "boston-seaport", 2),), sweeps=0)
    out = str(tmp_path / "out")
    make_synthetic(out, preset, 0, SIZE, workers=1, progress=False, images=False, version="v1.0-trainval")
    assert NuScenes(version="v1.0-trainval", dataroot=out, verbose=False).scene[0]["name"] == "scene-0103"
    assert not os.listdir(os.path.join(out, "sweeps", "LIDAR_TOP"))
    with pytest.raises(OutputExistsError):
        make_synthetic(out, preset, 0, SIZE, workers=1, progress=False, images=False)
    make_synthetic(out, preset, 0, SIZE, workers=1, progress=False, images=False, overwrite=True)
    assert os.listdir(out).count("v1.0-mini") == 1 and "v1.0-trainval" not in os.listdir(out)
    assert [p for p in os.listdir(tmp_path) if ".partial-" in p] == []


@pytest.mark.parametrize("kwargs, what", [
    ({"scenes": ["scene-9999"]}, "--scenes"), ({"scenes": []}, "--scenes"), ({"version": "v1.0-test"}, "--version"),
    ({"sweeps": -1}, "--sweeps")])
def test_bad_options_are_one_clear_error_and_write_nothing(tmp_path, kwargs, what):
    out = str(tmp_path / "out")
    with pytest.raises(InputError, match=what):
        make_synthetic(out, "trainval", progress=False, **kwargs)
    assert os.listdir(tmp_path) == []


def test_command_line_options():
    import argparse

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--out", "x", "--preset", "trainval", "--no-images", "--scenes", *PAIR,
                              "--sweeps", "0", "--version", "v1.0-trainval"])
    assert (args.preset, args.images, args.scenes, args.sweeps, args.version) == \
        ("trainval", False, list(PAIR), 0, "v1.0-trainval")
    defaults = parser.parse_args(["--out", "x"])
    assert (defaults.preset, defaults.images, defaults.scenes, defaults.sweeps, defaults.version) == \
        ("mini", True, None, None, None)
