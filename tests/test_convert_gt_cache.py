"""GT cache format: round trip of hand-made records, version and integrity checks, CLI help."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pyquaternion import Quaternion

from ddeval.data import gt_cache as gtc
from ddeval.errors import InputError


def _record(i: int, n_agents: int, steps: int) -> dict:
    rng = np.random.default_rng(i)
    fut_boxes = [rng.normal(size=(k, 7)) for k in range(1, steps + 1)]
    yaw = rng.uniform(-0.01, 0.01, 3)  # a LIDAR_TOP calibration: ~-90 deg yaw, small tilt
    q = np.array([np.cos(-np.pi / 4), yaw[0], yaw[1], np.sin(-np.pi / 4)])
    return {
        "token": f"tok{i}", "scene_token": "sc", "scene_name": "scene-0001", "timestamp": 1000 + i,
        "ego_fut": rng.normal(size=(6, 2)), "ego_fut_mask": np.arange(6) < steps, "command": i % 3,
        "fut_boxes": fut_boxes, "fut_box_names": [np.array(["car"] * len(b)) for b in fut_boxes],
        "agent_boxes": rng.normal(size=(n_agents, 7)), "agent_names": np.array(["pedestrian"] * n_agents),
        "agent_num_lidar_pts": np.arange(n_agents), "agent_num_radar_pts": np.arange(n_agents) * 2,
        "agent_global_xy": rng.normal(size=(n_agents, 2)) + 400, "agent_fut": rng.normal(size=(n_agents, 12, 2)),
        "agent_fut_mask": rng.random((n_agents, 12)) > 0.5, "agent_fut_yaw": rng.normal(size=(n_agents, 12)),
        "ego_global_xy": rng.normal(size=2) + 400,
        "fut_box_heading": [rng.uniform(-3, 3, len(b)) for b in fut_boxes],
        "fut_box_num_lidar_pts": [rng.integers(0, 3, len(b)) for b in fut_boxes],
        "fut_box_num_radar_pts": [rng.integers(0, 3, len(b)) for b in fut_boxes],
        "fut_box_instance": [rng.integers(0, 50, len(b)) for b in fut_boxes],
        "agent_instance": np.arange(n_agents) + 7, "agent_visibility": np.arange(n_agents) % 4 + 1,
        "lidar2ego_translation": np.array([0.94 + 0.01 * i, 0.0, 1.84]), "lidar2ego_rotation": q / np.linalg.norm(q),
        "bevplanner_boundaries": [rng.normal(size=(20, 2)).astype(np.float32) * 30 for _ in range(i % 3 + 1)],
        "bevplanner_map_fallback": i == 1,
        "ped_crossings": [rng.normal(size=(5, 2))] * (i % 2),
        "boundaries": [rng.normal(size=(k + 2, 2)) for k in range(i % 3)], "dividers": [rng.normal(size=(4, 2))],
    }


def _write(tmp_path, records, split="val"):
    folder = tmp_path / "gt_cache"
    folder.mkdir(exist_ok=True)
    sha = gtc.write_npz(folder / f"{split}.npz", gtc.pack_records(records))
    index = gtc.index_json({split: {"file": f"{split}.npz", "samples": len(records), "sha256": sha}}, {"x": 1})
    (folder / gtc.INDEX_NAME).write_text(json.dumps(index))
    return folder


def test_round_trip(tmp_path):
    records = [_record(0, 3, 6), _record(1, 0, 0), _record(2, 5, 2)]
    _write(tmp_path, records)
    for where in (tmp_path, tmp_path / "gt_cache", tmp_path / "gt_cache" / "index.json",
                  tmp_path / "gt_cache" / "val.npz"):
        cache = gtc.load_gt_cache(where, "val")
        assert len(cache) == 3 and cache.tokens == ["tok0", "tok1", "tok2"]
        for rec in records:
            s = cache[rec["token"]]
            assert (s.token, s.scene_token, s.scene_name, s.timestamp, s.command) == (
                rec["token"], "sc", "scene-0001", rec["timestamp"], rec["command"])
            for key in ("ego_fut", "ego_fut_mask", "ego_global_xy", "agent_boxes", "agent_names",
                        "agent_num_lidar_pts", "agent_num_radar_pts", "agent_instance", "agent_visibility",
                        "agent_global_xy", "agent_fut", "agent_fut_mask", "agent_fut_yaw"):
                np.testing.assert_array_equal(getattr(s, key), np.asarray(rec[key]).reshape(getattr(s, key).shape))
            assert len(s.fut_boxes) == len(rec["fut_boxes"])
            assert [len(s.ped_crossings), len(s.dividers), len(s.boundaries)] == [
                len(rec["ped_crossings"]), len(rec["dividers"]), len(rec["boundaries"])]
            for a, b in zip(s.fut_boxes + s.ped_crossings + s.boundaries + s.dividers,
                            rec["fut_boxes"] + rec["ped_crossings"] + rec["boundaries"] + rec["dividers"]):
                np.testing.assert_array_equal(a, b)
            annos = cache.map_annos(cache.index_of(rec["token"]))
            assert [len(annos[k]) for k in (0, 1, 2)] == [len(rec[k]) for k in ("ped_crossings", "dividers",
                                                                                  "boundaries")]
            assert all(np.array_equal(x, y) for k in (0, 1, 2) for x, y in zip(annos[k], s.map_annos()[k]))
            assert [list(n) for n in s.fut_box_names] == [list(n) for n in rec["fut_box_names"]]
            for key in ("fut_box_heading", "fut_box_num_lidar_pts", "fut_box_num_radar_pts", "fut_box_instance"):
                got = getattr(s, key)
                assert len(got) == len(rec[key]) and all(np.array_equal(a, b) for a, b in zip(got, rec[key]))
            # LIDAR_TOP calibration: stored as given, the matrix is the devkit's (pyquaternion) transform
            np.testing.assert_array_equal(s.lidar2ego_translation, rec["lidar2ego_translation"])
            np.testing.assert_array_equal(s.lidar2ego_rotation, rec["lidar2ego_rotation"])
            want = np.eye(4)
            want[:3, :3] = Quaternion(rec["lidar2ego_rotation"]).rotation_matrix
            want[:3, 3] = rec["lidar2ego_translation"]
            np.testing.assert_allclose(s.lidar2ego(), want, atol=1e-15)
            np.testing.assert_array_equal(cache.lidar2ego([cache.index_of(rec["token"])])[0], s.lidar2ego())
            # BEV-Planner's ego-frame boundaries: float32, bit for bit
            assert len(s.bevplanner_boundaries) == len(rec["bevplanner_boundaries"])
            for a, b in zip(s.bevplanner_boundaries, rec["bevplanner_boundaries"]):
                assert a.dtype == np.float32 and np.array_equal(a, b)
            assert s.bevplanner_map_fallback == rec["bevplanner_map_fallback"]
            assert all(np.array_equal(a, b) for a, b in zip(cache.bevplanner_boundaries(cache.index_of(rec["token"])),
                                                            rec["bevplanner_boundaries"]))
    assert cache.arrays["ego_fut"].shape == (3, 6, 2)
    assert cache.lidar2ego().shape == (3, 4, 4) and cache.lidar2ego([]).shape == (0, 4, 4)


def test_empty_split_round_trip(tmp_path):
    _write(tmp_path, [], "train")
    assert len(gtc.load_gt_cache(tmp_path, "train")) == 0


def test_npz_has_no_pickled_objects(tmp_path):
    folder = _write(tmp_path, [_record(0, 2, 3)])
    with np.load(folder / "val.npz", allow_pickle=False) as z:
        assert all(z[k].dtype != object for k in z.files)


def test_version_mismatch(tmp_path):
    folder = _write(tmp_path, [_record(0, 1, 1)])
    index = json.loads((folder / "index.json").read_text())
    index["format_version"] = 99
    (folder / "index.json").write_text(json.dumps(index))
    with pytest.raises(InputError, match="format_version 4.*found 99"):
        gtc.load_gt_cache(tmp_path)


@pytest.mark.parametrize("old", [1, 2, 3])
def test_older_cache_refused_by_version(tmp_path, old):
    """A version-3 cache (future boxes with >= 1 lidar point only, no point counts), a version-2 one (no LIDAR_TOP
    calibration or BEV-Planner boundaries) or a version-1 one names the version and the fix, not the missing
    arrays, whether read through the index or the npz."""
    folder = _write(tmp_path, [_record(0, 1, 1)])
    index = json.loads((folder / "index.json").read_text())
    index["format_version"] = old
    (folder / "index.json").write_text(json.dumps(index))
    with pytest.raises(InputError, match=f"format_version 4.*found {old}.*create-data --overwrite"):
        gtc.load_gt_cache(tmp_path)
    arrays = gtc.pack_records([_record(0, 1, 1)])
    arrays["format_version"] = np.array(old, dtype=np.int64)
    for key in ("lidar2ego_translation", "bevplanner_boundary_points", "fut_box_heading", "fut_box_num_radar_pts",
                "agent_visibility"):
        arrays.pop(key)
    gtc.write_npz(tmp_path / "val.npz", arrays)
    with pytest.raises(InputError, match=f"format_version 4.*found {old}.*create-data --overwrite"):
        gtc.load_gt_cache(tmp_path / "val.npz")


def test_not_a_gt_cache(tmp_path):
    with pytest.raises(InputError, match="gt_cache/index.json"):
        gtc.load_gt_cache(tmp_path)
    (tmp_path / "index.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(InputError, match="format 'ddeval-gt-cache'"):
        gtc.load_gt_cache(tmp_path)


def test_unknown_split_and_damaged_file(tmp_path):
    folder = _write(tmp_path, [_record(0, 1, 1)])
    with pytest.raises(InputError, match=r"splits \['val'\]"):
        gtc.load_gt_cache(tmp_path, "train")
    data = bytearray((folder / "val.npz").read_bytes())
    data[-10] ^= 0xFF
    (folder / "val.npz").write_bytes(bytes(data))
    with pytest.raises(InputError, match="SHA-256"):
        gtc.load_gt_cache(tmp_path)


def test_unknown_token(tmp_path):
    _write(tmp_path, [_record(0, 1, 1)])
    with pytest.raises(InputError, match="unknown token 'nope'"):
        gtc.load_gt_cache(tmp_path)["nope"]


def test_cli_help_mentions_trust(capsys):
    from ddeval.cli import main

    with pytest.raises(SystemExit):
        main(["create-data", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "trusted" in text and "--dataroot" in text and "--overwrite" in text and "v1.0-trainval" in text
