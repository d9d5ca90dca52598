"""`ddeval create-data` end to end on the tiny synthetic dataset: schema, frames, futures, map, GT cache, outputs.

Expected values are computed independently from the raw JSON tables with pyquaternion (not through ddeval code).
"""
from __future__ import annotations

import json
import os
import pickle

import numpy as np
import pytest
from pyquaternion import Quaternion

from ddeval.anchors.extract import extract
from ddeval.data.info_file import load_infos
from ddeval.data.convert import create_data
from ddeval.data.gt_cache import load_gt_cache
from ddeval.vocab import command_index
from ddeval.errors import InputError, OutputExistsError


# ------------------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def converted(tiny_root, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("create_data") / "infos")
    summary = create_data(tiny_root, "v1.0-mini", out, workers=2, progress=False)
    return out, summary


@pytest.fixture(scope="module")
def infos(converted):
    out, _ = converted
    data = {}
    for split in ("train", "val"):
        with open(os.path.join(out, f"{split}.pkl"), "rb") as f:
            data[split] = pickle.load(f)  # our own output: trusted
    return data


@pytest.fixture(scope="module")
def tables(tiny_root):
    """The raw JSON tables, indexed by token."""
    def load(name):
        with open(os.path.join(tiny_root, "v1.0-mini", f"{name}.json")) as f:
            return {r["token"]: r for r in json.load(f)}
    t = {n: load(n) for n in ("sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor",
                              "sample_annotation", "scene", "log", "instance", "category")}
    lidar_sensor = {tok for tok, s in t["sensor"].items() if s["channel"] == "LIDAR_TOP"}
    t["lidar_key"] = {sd["sample_token"]: sd for sd in t["sample_data"].values()
                      if sd["is_key_frame"] and t["calibrated_sensor"][sd["calibrated_sensor_token"]]["sensor_token"]
                      in lidar_sensor}
    return t


def _pose(translation, rotation) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Quaternion(rotation).rotation_matrix
    m[:3, 3] = translation
    return m


def _lidar2global(tables, sample_token) -> np.ndarray:
    sd = tables["lidar_key"][sample_token]
    cs = tables["calibrated_sensor"][sd["calibrated_sensor_token"]]
    ep = tables["ego_pose"][sd["ego_pose_token"]]
    return _pose(ep["translation"], ep["rotation"]) @ _pose(cs["translation"], cs["rotation"])


def _all(infos):
    return infos["train"]["infos"] + infos["val"]["infos"]


# -------------------------------------------------------------------------------------------------------- schema
SCALAR = {"lidar_path": str, "token": str, "scene_token": str, "timestamp": int, "map_location": str}
POSE_LISTS = {"lidar2ego_translation": 3, "lidar2ego_rotation": 4, "ego2global_translation": 3,
              "ego2global_rotation": 4}
# name: (dtype, shape with N = number of annotations)
ARRAYS = {"gt_boxes": ("float64", ("N", 7)), "gt_velocity": ("float64", ("N", 2)), "num_lidar_pts": ("int64", ("N",)),
          "num_radar_pts": ("int64", ("N",)), "valid_flag": ("bool", ("N",)),
          "gt_agent_fut_trajs": ("float32", ("N", 12, 2)), "gt_agent_fut_masks": ("float32", ("N", 12)),
          "gt_ego_fut_trajs": ("float32", (6, 2)), "gt_ego_fut_masks": ("float32", (6,)),
          "gt_ego_fut_cmd": ("float32", (3,)), "ego_status": ("float32", (10,))}
KEY_ORDER = ["lidar_path", "token", "sweeps", "cams", "scene_token", "lidar2ego_translation", "lidar2ego_rotation",
             "ego2global_translation", "ego2global_rotation", "timestamp", "map_location", "map_annos", "gt_boxes",
             "gt_names", "gt_velocity", "num_lidar_pts", "num_radar_pts", "valid_flag", "instance_inds",
             "gt_agent_fut_trajs", "gt_agent_fut_masks", "gt_ego_fut_trajs", "gt_ego_fut_masks", "gt_ego_fut_cmd",
             "ego_status"]
SENSOR_KEYS = ["data_path", "type", "sample_data_token", "sensor2ego_translation", "sensor2ego_rotation",
               "ego2global_translation", "ego2global_rotation", "timestamp", "sensor2lidar_rotation",
               "sensor2lidar_translation"]
CAMS = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]


def test_pickle_layout_and_splits(infos, converted, tables):
    _, summary = converted
    for split in ("train", "val"):
        assert list(infos[split]) == ["infos", "metadata"]
        assert infos[split]["metadata"] == {"version": "v1.0-mini"}
    names = {tok: s["name"] for tok, s in tables["scene"].items()}
    assert {names[i["scene_token"]] for i in infos["train"]["infos"]} == {"scene-0061"}  # mini_train
    assert {names[i["scene_token"]] for i in infos["val"]["infos"]} == {"scene-0103"}  # mini_val
    assert summary["samples"] == {"train": 10, "val": 10}
    assert sum(summary["samples"].values()) == len(tables["sample"])


def test_schema_field_by_field(infos):
    for info in _all(infos):
        assert list(info) == KEY_ORDER
        for key, typ in SCALAR.items():
            assert type(info[key]) is typ, key
        for key, n in POSE_LISTS.items():
            assert isinstance(info[key], list) and len(info[key]) == n, key
        n = len(info["gt_boxes"])
        for key, (dtype, shape) in ARRAYS.items():
            arr = info[key]
            assert isinstance(arr, np.ndarray), key
            assert arr.dtype == np.dtype(dtype), (key, arr.dtype)
            assert arr.shape == tuple(n if s == "N" else s for s in shape), (key, arr.shape)
        assert info["gt_names"].dtype.kind == "U" and info["gt_names"].shape == (n,)
        assert isinstance(info["instance_inds"], list) and len(info["instance_inds"]) == n
        assert all(type(i) is int for i in info["instance_inds"])
        assert list(info["map_annos"]) == [1, 0, 2]
        for lines in info["map_annos"].values():
            assert all(ln.dtype == np.float64 and ln.ndim == 2 and ln.shape[1] == 2 for ln in lines)
        assert list(info["cams"]) == CAMS
        for cam, entry in info["cams"].items():
            assert list(entry) == SENSOR_KEYS + ["cam_intrinsic"] and entry["type"] == cam
            assert entry["cam_intrinsic"].shape == (3, 3) and entry["cam_intrinsic"].dtype == np.float64
            assert entry["sensor2lidar_rotation"].shape == (3, 3)
            assert entry["sensor2lidar_translation"].shape == (3,)
        assert len(info["sweeps"]) <= 10
        for entry in info["sweeps"]:
            assert list(entry) == SENSOR_KEYS and entry["type"] == "lidar"
        assert os.path.isfile(info["lidar_path"])
        np.testing.assert_array_equal(info["valid_flag"], info["num_lidar_pts"] + info["num_radar_pts"] > 0)
        assert info["gt_ego_fut_cmd"].sum() == 1


def test_sweeps_follow_prev_links(infos):
    by_scene = {}
    for info in sorted(_all(infos), key=lambda i: i["timestamp"]):
        by_scene.setdefault(info["scene_token"], []).append(info)
    for scene in by_scene.values():
        assert scene[0]["sweeps"] == []  # first keyframe: no earlier lidar data
        counts = [len(i["sweeps"]) for i in scene]
        assert counts == sorted(counts) and counts[-1] > 0
        for info in scene:
            ts = [s["timestamp"] for s in info["sweeps"]]
            assert ts == sorted(ts, reverse=True) and all(t < info["timestamp"] for t in ts)


# --------------------------------------------------------------------------------------------------------- frames
def test_ego_future_is_next_lidar_poses_in_current_lidar_frame(infos, tables):
    for info in _all(infos):
        tok = info["token"]
        g2l = np.linalg.inv(_lidar2global(tables, tok))
        expected, nxt = [], tables["sample"][tok]["next"]
        while nxt and len(expected) < 6:
            expected.append((g2l @ _lidar2global(tables, nxt)[:, 3])[:2])
            nxt = tables["sample"][nxt]["next"]
        k = len(expected)
        mask = info["gt_ego_fut_masks"]
        np.testing.assert_array_equal(mask, [1.0] * k + [0.0] * (6 - k))
        positions = np.cumsum(info["gt_ego_fut_trajs"].astype(np.float64), axis=0)
        if k:
            np.testing.assert_allclose(positions[:k], np.array(expected), atol=1e-4)
        np.testing.assert_array_equal(info["gt_ego_fut_trajs"][k:], 0.0)


def test_command_rule():
    assert command_index(2.0) == 0 and command_index(5.0) == 0  # right: x >= 2 m
    assert command_index(-2.0) == 1 and command_index(-7.0) == 1  # left: x <= -2 m
    assert command_index(1.999) == 2 and command_index(-1.999) == 2 and command_index(0.0) == 2


def test_command_matches_last_future_position(infos):
    from ddeval.vocab import COMMANDS

    for info in _all(infos):
        x = np.cumsum(info["gt_ego_fut_trajs"].astype(np.float64), axis=0)[-1, 0]
        want = "right" if x >= 2 else "left" if x <= -2 else "straight"
        assert COMMANDS[int(np.argmax(info["gt_ego_fut_cmd"]))] == want


# hand-written from spec/data.md §1.4; anything else keeps its raw category name
EXPECTED_NAMES = {
    "movable_object.barrier": "barrier", "vehicle.bicycle": "bicycle", "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus", "vehicle.car": "car", "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle", "human.pedestrian.adult": "pedestrian", "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian", "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone", "vehicle.trailer": "trailer", "vehicle.truck": "truck",
}


def test_boxes_back_to_global_equal_annotations(infos, tables):
    inst_index = {tok: i for i, tok in enumerate(tables["instance"])}
    for info in _all(infos):
        l2g = _lidar2global(tables, info["token"])
        anns = [a for a in tables["sample_annotation"].values() if a["sample_token"] == info["token"]]
        assert len(anns) == len(info["gt_boxes"])
        q_l2g = Quaternion(matrix=l2g[:3, :3])
        for box, name, ind in zip(info["gt_boxes"], info["gt_names"], info["instance_inds"]):
            centre = (l2g @ np.r_[box[:3], 1.0])[:3]
            match = [a for a in anns if np.allclose(a["translation"], centre, atol=1e-6)]
            assert len(match) == 1
            ann = match[0]
            np.testing.assert_allclose(box[3:6], np.array(ann["size"])[[1, 0, 2]])  # [l, w, h] from [w, l, h]
            heading = (q_l2g * Quaternion(axis=[0, 0, 1], angle=box[6])).rotation_matrix[:, 0]
            want = Quaternion(ann["rotation"]).rotation_matrix[:, 0]
            np.testing.assert_allclose(heading[:2] / np.linalg.norm(heading[:2]), want[:2] / np.linalg.norm(want[:2]),
                                       atol=1e-3)
            assert inst_index[ann["instance_token"]] == ind
            category = tables["category"][tables["instance"][ann["instance_token"]]["category_token"]]["name"]
            assert name == EXPECTED_NAMES.get(category, category)


def test_agent_futures_follow_annotations(infos, tables):
    checked = 0
    for info in _all(infos):
        l2g = _lidar2global(tables, info["token"])
        g2l = np.linalg.inv(l2g)
        by_centre = {tuple(np.round((l2g @ np.r_[b[:3], 1])[:3], 4)): i for i, b in enumerate(info["gt_boxes"])}
        for ann in (a for a in tables["sample_annotation"].values() if a["sample_token"] == info["token"]):
            i = by_centre[tuple(np.round(ann["translation"], 4))]
            fut, nxt = [], ann["next"]
            t0 = tables["sample"][ann["sample_token"]]["timestamp"]
            while nxt and len(fut) < 12:
                a = tables["sample_annotation"][nxt]
                if (tables["sample"][a["sample_token"]]["timestamp"] - t0) / 1e6 >= 6.15:
                    break
                fut.append((g2l @ np.r_[a["translation"], 1])[:2])
                nxt = a["next"]
            k = len(fut)
            np.testing.assert_array_equal(info["gt_agent_fut_masks"][i], [1.0] * k + [0.0] * (12 - k))
            if k:
                got = np.cumsum(info["gt_agent_fut_trajs"][i].astype(np.float64), axis=0)[:k] + info["gt_boxes"][i, :2]
                # SparseDrive's 2-D yaw-only route vs the exact 3-D transform: equal up to pitch/roll effects
                np.testing.assert_allclose(got, np.array(fut), atol=0.05)
                checked += 1
    assert checked > 50


def test_future_boxes_in_gt_cache(converted, tables):
    """Every annotation of the next keyframes (v4: no point filter), with its point counts and instance row."""
    out, _ = converted
    instance_row = {tok: k for k, tok in enumerate(tables["instance"])}
    counts = {"no_lidar": 0, "radar_only": 0}
    for split in ("train", "val"):
        cache = load_gt_cache(out, split)
        for i in range(len(cache)):
            s = cache[i]
            g2l = np.linalg.inv(_lidar2global(tables, s.token))
            nxt = tables["sample"][s.token]["next"]
            assert len(s.fut_boxes) == int(s.ego_fut_mask.sum())
            for t in range(len(s.fut_boxes)):
                anns = [a for a in tables["sample_annotation"].values() if a["sample_token"] == nxt]
                want = np.array([(g2l @ np.r_[a["translation"], 1])[:3] for a in anns]).reshape(-1, 3)
                got = s.fut_boxes[t]
                assert got.shape == (len(anns), 7)
                for a, centre in zip(anns, want):
                    j = int(np.argmin(np.linalg.norm(got[:, :3] - centre, axis=1)))
                    np.testing.assert_allclose(got[j, :3], centre, atol=1e-6)
                    np.testing.assert_allclose(got[j, 3:6], np.array(a["size"])[[1, 0, 2]])
                    assert s.fut_box_num_lidar_pts[t][j] == a["num_lidar_pts"]
                    assert s.fut_box_num_radar_pts[t][j] == a["num_radar_pts"]
                    assert s.fut_box_instance[t][j] == instance_row[a["instance_token"]]
                    counts["no_lidar"] += a["num_lidar_pts"] == 0
                    counts["radar_only"] += a["num_lidar_pts"] == 0 and a["num_radar_pts"] > 0
                nxt = tables["sample"][nxt]["next"]
    assert counts["no_lidar"] > 0 and counts["radar_only"] > 0  # the cases the v3 cache dropped are there


def _wrap(angle):
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def test_agent_motion_fields_in_gt_cache(converted, tables):
    """Global centres, radar points, ego position and future yaw (the annotation chain's heading, lidar frame)."""
    out, _ = converted
    checked = 0
    for split in ("train", "val"):
        cache = load_gt_cache(out, split)
        for i in range(len(cache)):
            s = cache[i]
            sd = tables["lidar_key"][s.token]
            np.testing.assert_allclose(s.ego_global_xy, tables["ego_pose"][sd["ego_pose_token"]]["translation"][:2])
            g2l = np.linalg.inv(_lidar2global(tables, s.token))
            anns = [a for a in tables["sample_annotation"].values() if a["sample_token"] == s.token]
            assert len(anns) == len(s.agent_boxes)
            for ann in anns:
                j = int(np.argmin(np.linalg.norm(s.agent_global_xy - ann["translation"][:2], axis=1)))
                np.testing.assert_allclose(s.agent_global_xy[j], ann["translation"][:2], atol=1e-9)
                assert s.agent_num_radar_pts[j] == ann["num_radar_pts"]
                assert s.agent_visibility[j] == int(ann["visibility_token"])
                assert s.agent_instance[j] == list(tables["instance"]).index(ann["instance_token"])
                yaws, nxt = [], ann["next"]
                while nxt and len(yaws) < int(s.agent_fut_mask[j].sum()):
                    a = tables["sample_annotation"][nxt]
                    rot = g2l[:3, :3] @ Quaternion(a["rotation"]).rotation_matrix
                    yaws.append(np.arctan2(rot[1, 0], rot[0, 0]))
                    nxt = a["next"]
                k = len(yaws)
                want = np.array(yaws + [yaws[-1] if k else s.agent_boxes[j, 6]] * (12 - k))
                np.testing.assert_allclose(_wrap(s.agent_fut_yaw[j] - want), 0.0, atol=1e-3)
                checked += k > 0
    assert checked > 50


def test_motion_gt_from_cache_equals_devkit_route(converted, tiny_nusc):
    """The cache's motion GT = the reference's ``load_gt`` route through PredictHelper (motion_gt_from_nusc)."""
    from ddeval.metrics.motion import motion_gt_from_cache, motion_gt_from_nusc

    out, _ = converted
    cache = load_gt_cache(out, "val")
    want = motion_gt_from_nusc(tiny_nusc, cache.tokens)
    got = motion_gt_from_cache(cache, range(len(cache)))
    assert len(got.sample) == len(want.sample) > 0
    # both are in per-sample annotation order
    np.testing.assert_array_equal(got.sample, want.sample)
    assert list(got.name) == list(want.name)
    np.testing.assert_allclose(got.xy, want.xy, atol=1e-9)
    np.testing.assert_array_equal(got.num_pts, want.num_pts)
    np.testing.assert_array_equal(got.valid, want.valid)
    np.testing.assert_allclose(got.traj, want.traj, atol=1e-4)


# ------------------------------------------------------------------------------------------------------------ map
def _map_geometry(tiny_root, location):
    """Global-frame shapely outlines straight from the expansion JSON: divider lines, crossing and road outlines."""
    from shapely.geometry import LineString, Polygon

    with open(os.path.join(tiny_root, "maps", "expansion", f"{location}.json")) as f:
        m = json.load(f)
    nodes = {n["token"]: (n["x"], n["y"]) for n in m["node"]}
    lines = {ln["token"]: ln["node_tokens"] for ln in m["line"]}
    polys = {p["token"]: p for p in m["polygon"]}

    def polygon(rec):
        p = polys[rec["polygon_token"]]
        return Polygon([nodes[t] for t in p["exterior_node_tokens"]],
                       [[nodes[t] for t in h["node_tokens"]] for h in p["holes"] if h["node_tokens"]])
    # crossings: the area (the contour may run along the ROI border where a crossing is cut); boundaries: outlines
    return {"divider": [LineString([nodes[t] for t in lines[r["line_token"]]])
                        for layer in ("lane_divider", "road_divider") for r in m[layer]],
            "ped_crossing": [polygon(r) for r in m["ped_crossing"]],
            "boundary": [polygon(r).boundary for layer in ("road_segment", "lane") for r in m[layer]]}


def test_map_polylines_inside_roi_and_on_map(infos, tables, tiny_root):
    from shapely import STRtree
    from shapely.geometry import Point

    cache = {}
    counts = {1: 0, 0: 0, 2: 0}
    for info in _all(infos):
        annos = info["map_annos"]
        for label, (hx, hy) in ((1, (15, 30)), (0, (15, 30)), (2, (14.8, 29.8))):
            for line in annos[label]:
                assert np.all(np.abs(line[:, 0]) <= hx + 1e-6) and np.all(np.abs(line[:, 1]) <= hy + 1e-6)
        loc = info["map_location"]
        if loc not in cache:
            geoms = _map_geometry(tiny_root, loc)
            cache[loc] = {k: (STRtree(v), v) for k, v in geoms.items()}
        l2g = _lidar2global(tables, info["token"])
        yaw = np.arctan2(l2g[1, 0], l2g[0, 0])  # the 2-D map frame: rotate by the lidar heading only
        c, s = np.cos(yaw), np.sin(yaw)
        for label, kind in ((1, "divider"), (0, "ped_crossing"), (2, "boundary")):
            tree, geoms = cache[loc][kind]
            for line in annos[label]:
                for p in line @ np.array([[c, s], [-s, c]]) + l2g[:2, 3]:  # lidar -> global
                    near = tree.query(Point(p).buffer(0.05))
                    assert min(geoms[j].distance(Point(p)) for j in near) < 0.01  # on a map element (1 cm)
                counts[label] += 1
    assert all(n > 0 for n in counts.values()), counts


# -------------------------------------------------------------------------------------------------------- loaders
def test_loads_through_anchor_extractor(converted):
    out, _ = converted
    infos, meta = load_infos(os.path.join(out, "train.pkl"))
    assert meta == {"version": "v1.0-mini"} and len(infos) == 10
    plan = extract(infos, "plan")
    assert plan.stats["infos"] == 10 and sum(plan.counts().values()) == 10 - 6
    for kind in ("motion", "det", "map"):
        assert extract(infos, kind).stats["infos"] == 10


def test_gt_cache_matches_infos(converted, infos):
    out, _ = converted
    for split in ("train", "val"):
        cache = load_gt_cache(out, split)
        ordered = sorted(infos[split]["infos"], key=lambda i: i["timestamp"])
        assert cache.tokens == [i["token"] for i in ordered]
        for info in ordered:
            s = cache[info["token"]]
            np.testing.assert_allclose(s.ego_fut, np.cumsum(info["gt_ego_fut_trajs"].astype(np.float64), 0),
                                       atol=1e-4)
            np.testing.assert_array_equal(s.ego_fut_mask, info["gt_ego_fut_masks"] > 0)
            assert s.command == int(np.argmax(info["gt_ego_fut_cmd"]))
            np.testing.assert_array_equal(s.agent_boxes, info["gt_boxes"])
            np.testing.assert_array_equal(s.agent_names, info["gt_names"])
            np.testing.assert_array_equal(s.agent_num_lidar_pts, info["num_lidar_pts"])
            fut = np.cumsum(info["gt_agent_fut_trajs"].astype(np.float64), 1) + info["gt_boxes"][:, None, :2]
            np.testing.assert_allclose(s.agent_fut, fut, atol=1e-4)
            annos = s.map_annos()
            for label in (0, 1, 2):
                assert len(annos[label]) == len(info["map_annos"][label])
                for a, b in zip(annos[label], info["map_annos"][label]):
                    np.testing.assert_array_equal(a, b)
            np.testing.assert_array_equal(s.agent_num_radar_pts, info["num_radar_pts"])
            np.testing.assert_array_equal(s.agent_instance, info["instance_inds"])
            assert s.scene_token == info["scene_token"] and s.timestamp == info["timestamp"]


# -------------------------------------------------------------------------------------------------------- outputs
def test_refuses_to_overwrite(converted, tiny_root):
    out, _ = converted
    before = os.path.getmtime(os.path.join(out, "val.pkl"))
    with pytest.raises(OutputExistsError):
        create_data(tiny_root, "v1.0-mini", out, workers=1, progress=False)
    assert os.path.getmtime(os.path.join(out, "val.pkl")) == before


def test_overwrite_and_serial_path_give_same_infos(converted, tiny_root, tmp_path, infos):
    out = str(tmp_path / "again")
    create_data(tiny_root, "v1.0-mini", out, workers=1, progress=False)
    create_data(tiny_root, "v1.0-mini", out, workers=1, overwrite=True, progress=False)
    with open(os.path.join(out, "val.pkl"), "rb") as f:
        again = pickle.load(f)
    assert [i["token"] for i in again["infos"]] == [i["token"] for i in infos["val"]["infos"]]
    np.testing.assert_array_equal(again["infos"][3]["gt_boxes"], infos["val"]["infos"][3]["gt_boxes"])


def test_failure_leaves_no_output(tiny_root, tmp_path, monkeypatch):
    import ddeval.data.convert as convert

    def boom(*args, **kwargs):
        raise InputError("test", "nothing", "a forced failure")

    monkeypatch.setattr(convert, "build_scene", boom)
    out = tmp_path / "failed"
    with pytest.raises(InputError):
        create_data(tiny_root, "v1.0-mini", str(out), workers=1, progress=False)
    assert not out.exists() or not any(out.rglob("*"))


# ---------------------------------------------------------------------------------------------- velocity / CAN bus
def test_velocity_matches_devkit_and_keeps_nan(infos, tiny_nusc):
    n_nan = 0
    for info in _all(infos):
        sample = tiny_nusc.get("sample", info["token"])
        sd = tiny_nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        cs = tiny_nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        ep = tiny_nusc.get("ego_pose", sd["ego_pose_token"])
        to_lidar = (Quaternion(cs["rotation"]).inverse.rotation_matrix
                    @ Quaternion(ep["rotation"]).inverse.rotation_matrix)
        want = np.array([(to_lidar @ np.r_[tiny_nusc.box_velocity(a)[:2], 0.0])[:2] for a in sample["anns"]])
        np.testing.assert_allclose(info["gt_velocity"], want.reshape(-1, 2), atol=1e-9)  # NaN == NaN here
        n_nan += int(np.isnan(info["gt_velocity"]).any(axis=1).sum())
    assert n_nan > 0  # single-annotation instances: NaN is kept (the dataset zeroes it later)


def test_ego_status_is_nearest_can_message(infos, tables, tiny_root):
    for info in _all(infos):
        name = tables["scene"][info["scene_token"]]["name"]
        with open(os.path.join(tiny_root, "can_bus", f"{name}_pose.json")) as f:
            pose = json.load(f)
        with open(os.path.join(tiny_root, "can_bus", f"{name}_steeranglefeedback.json")) as f:
            steer = json.load(f)

        def nearest(msgs):  # smallest |dt|, the later message on a tie
            dts = [abs(m["utime"] - info["timestamp"]) for m in msgs]
            return max((i for i, d in enumerate(dts) if d == min(dts)))
        p, s = pose[nearest(pose)], steer[nearest(steer)]
        want = p["accel"] + p["rotation_rate"] + p["vel"] + [s["value"]]
        np.testing.assert_allclose(info["ego_status"], np.array(want, dtype=np.float32))


def test_scene_without_can_bus_gets_zeros_and_a_warning(tiny_root, tmp_path):
    root = tmp_path / "d"
    root.mkdir()
    for name in os.listdir(tiny_root):
        if name != "can_bus":
            os.symlink(os.path.join(tiny_root, name), root / name)
    (root / "can_bus").mkdir()
    for name in os.listdir(os.path.join(tiny_root, "can_bus")):
        if name.startswith("scene-0061"):
            os.symlink(os.path.join(tiny_root, "can_bus", name), root / "can_bus" / name)
    summary = create_data(str(root), "v1.0-mini", str(tmp_path / "out"), workers=1, progress=False)
    assert any("scene-0103" in w and "ego_status" in w for w in summary["warnings"])
    with open(tmp_path / "out" / "val.pkl", "rb") as f:
        val = pickle.load(f)["infos"]  # scene-0103 = mini_val
    assert all(np.all(i["ego_status"] == 0) for i in val)
    with open(tmp_path / "out" / "train.pkl", "rb") as f:
        assert all(np.any(i["ego_status"] != 0) for i in pickle.load(f)["infos"])


def test_kmeans_cli_reads_the_output(converted, tmp_path):
    from ddeval.cli import main

    out, _ = converted
    assert main(["--quiet", "kmeans", "--infos", os.path.join(out, "train.pkl"), "--kind", "det", "--k", "4",
                 "--out", str(tmp_path), "--no-plot"]) == 0
    assert (tmp_path / "kmeans_det_4.npz").is_file()
