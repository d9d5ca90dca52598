"""The synthetic dataset judged by nuscenes-devkit: tables, chains, sensors, maps and CAN bus."""
from __future__ import annotations

import os

import numpy as np
import pytest
from nuscenes.utils.data_classes import LidarPointCloud
from nuscenes.utils.geometry_utils import points_in_box, view_points
from pyquaternion import Quaternion

from ddeval.synthetic.city import LOCATIONS, build_city
from ddeval.synthetic.generate import PRESETS, token
from ddeval.vocab import CAMERAS
from ddeval.synthetic.tables import TABLE_NAMES

DETECTION_CLASSES = {"vehicle.car", "vehicle.truck", "vehicle.bus.rigid", "vehicle.trailer", "vehicle.motorcycle",
                     "vehicle.bicycle", "human.pedestrian.adult", "human.pedestrian.child",
                     "movable_object.barrier", "movable_object.trafficcone"}


def test_all_tables_and_splits(tiny_root, tiny_nusc):
    from nuscenes.utils.splits import create_splits_scenes

    for name in TABLE_NAMES:
        assert os.path.isfile(os.path.join(tiny_root, "v1.0-mini", f"{name}.json")), name
    splits = create_splits_scenes()
    names = [s["name"] for s in tiny_nusc.scene]
    assert names == ["scene-0061", "scene-0103"]
    assert "scene-0061" in splits["mini_train"] and "scene-0103" in splits["mini_val"]
    assert all(s["nbr_samples"] >= 8 for s in tiny_nusc.scene)
    assert {c["name"] for c in tiny_nusc.category} >= DETECTION_CLASSES
    assert {v["token"] for v in tiny_nusc.visibility} == {"1", "2", "3", "4"}


def test_mini_preset_matches_real_mini_layout():
    scenes = PRESETS["mini"].scenes
    assert len(scenes) == 10
    assert sum(n for _, _, n in scenes) == 404
    from nuscenes.utils.splits import create_splits_scenes

    splits = create_splits_scenes()
    assert sorted(name for name, _, _ in scenes) == sorted(splits["mini_train"] + splits["mini_val"])
    assert sum(n for name, _, n in scenes if name in splits["mini_val"]) == 81


def test_sample_chains(tiny_nusc):
    for scene in tiny_nusc.scene:
        tokens, token_ = [], scene["first_sample_token"]
        while token_:
            tokens.append(token_)
            token_ = tiny_nusc.get("sample", token_)["next"]
        assert len(tokens) == scene["nbr_samples"] and tokens[-1] == scene["last_sample_token"]
        times = [tiny_nusc.get("sample", t)["timestamp"] for t in tokens]
        assert np.allclose(np.diff(times), 5e5, atol=2e4)  # 2 Hz keyframes
        first = tiny_nusc.get("sample", tokens[0])
        assert tiny_nusc.get("sample_data", first["data"]["LIDAR_TOP"])["prev"] == ""
        assert set(first["data"]) == set(CAMERAS) | {"LIDAR_TOP"}


def test_sample_data_chains_and_sweeps(tiny_nusc):
    samples = {s["token"]: s for s in tiny_nusc.sample}
    for sd in tiny_nusc.sample_data:
        if sd["next"]:
            nxt = tiny_nusc.get("sample_data", sd["next"])
            assert nxt["prev"] == sd["token"] and nxt["timestamp"] > sd["timestamp"]
            assert nxt["channel"] == sd["channel"]
        if not sd["is_key_frame"]:  # a sweep belongs to the next keyframe
            sample = samples[sd["sample_token"]]
            assert sample["timestamp"] > sd["timestamp"]
            assert tiny_nusc.get("sample", sample["prev"])["timestamp"] < sd["timestamp"]
        assert os.path.isfile(os.path.join(tiny_nusc.dataroot, sd["filename"]))


def test_get_sample_data_boxes_and_velocity(tiny_nusc):
    sample = tiny_nusc.sample[4]
    _, boxes, _ = tiny_nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
    assert len(boxes) == len(sample["anns"]) > 0
    seen_in_camera = 0
    for channel in CAMERAS:
        path, cam_boxes, K = tiny_nusc.get_sample_data(sample["data"][channel])
        assert path.endswith(".jpg") and K.shape == (3, 3)
        seen_in_camera += len(cam_boxes)
    assert seen_in_camera > 0
    moving = 0
    for ann_token in sample["anns"]:
        ann = tiny_nusc.get("sample_annotation", ann_token)
        v = tiny_nusc.box_velocity(ann_token)
        if ann["prev"] or ann["next"]:
            assert np.all(np.isfinite(v))
            moving += np.linalg.norm(v[:2]) > 0.5
    assert moving > 0
    assert len(tiny_nusc.get_boxes(sample["data"]["LIDAR_TOP"])) == len(sample["anns"])


def test_lidar_points_on_boxes_and_ground(tiny_nusc):
    """num_lidar_pts equals the devkit's points_in_box count; points lie on the ground or on objects."""
    for sample in tiny_nusc.sample[::3]:
        lidar_token = sample["data"]["LIDAR_TOP"]
        path, boxes, _ = tiny_nusc.get_sample_data(lidar_token)
        pc = LidarPointCloud.from_file(path)
        assert pc.points.shape[0] == 4 and pc.points.shape[1] > 10000
        inside_any = np.zeros(pc.points.shape[1], dtype=bool)
        for box in boxes:
            inside = points_in_box(box, pc.points[:3])
            ann = tiny_nusc.get("sample_annotation", box.token)
            assert inside.sum() == ann["num_lidar_pts"], ann["category_name"]
            inside_any |= inside
        sd = tiny_nusc.get("sample_data", lidar_token)
        cs = tiny_nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pose = tiny_nusc.get("ego_pose", sd["ego_pose_token"])
        pts = Quaternion(cs["rotation"]).rotation_matrix @ pc.points[:3] + np.array(cs["translation"])[:, None]
        pts = Quaternion(pose["rotation"]).rotation_matrix @ pts + np.array(pose["translation"])[:, None]
        on_ground = np.abs(pts[2]) < 0.05
        assert np.mean(on_ground | inside_any) > 0.97  # the rest hit objects beyond the annotation rules
        assert not np.any(on_ground & inside_any & (pts[2] > 0.05))


def _scene_world(scene_name: str, seed: int = 0):
    """Rebuild the simulated world of one tiny scene (generation is deterministic)."""
    from ddeval.synthetic.generate import scene_world

    return scene_world("tiny", scene_name, seed)


def test_projected_box_centres_land_on_their_painted_pixels(tiny_nusc):
    """The devkit's projection of a box centre hits pixels the renderer painted for that very object."""
    from ddeval.synthetic.camera import prepare_ground, render_camera
    from ddeval.geometry import transform_matrix

    scene = tiny_nusc.scene[1]
    city, world = _scene_world(scene["name"])
    ground = prepare_ground(city.layers)
    t0 = tiny_nusc.get("sample", scene["first_sample_token"])["timestamp"]
    hits = total = 0
    sample = tiny_nusc.get("sample", scene["first_sample_token"])
    for _ in range(3):
        for channel in CAMERAS:
            sd = tiny_nusc.get("sample_data", sample["data"][channel])
            _, boxes, K = tiny_nusc.get_sample_data(sd["token"])
            cs = tiny_nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            pose = tiny_nusc.get("ego_pose", sd["ego_pose_token"])
            cam2global = transform_matrix(pose["translation"], pose["rotation"]) @ transform_matrix(
                cs["translation"], cs["rotation"])
            objects = world.objects_at((sd["timestamp"] - t0) / 1e6, 80.0)
            _, instance = render_camera(ground, objects, K, cam2global, sd["width"], sd["height"])
            for box in boxes:
                ann = tiny_nusc.get("sample_annotation", box.token)
                u, v = view_points(box.center[:, None], K, normalize=True)[:2, 0]
                if ann["visibility_token"] != "4" or not (0 <= u < sd["width"] and 0 <= v < sd["height"]):
                    continue
                index = instance[int(v), int(u)]
                total += 1
                hits += index >= 0 and token("instance", scene["name"], int(objects.ids[index])) == \
                    ann["instance_token"]
        if not sample["next"]:
            break
        sample = tiny_nusc.get("sample", sample["next"])
    assert total >= 5
    assert hits / total >= 0.9


def test_map_expansion_loads_and_returns_drawn_elements(tiny_root):
    from nuscenes.map_expansion.map_api import NuScenesMap

    for location in LOCATIONS:
        nmap = NuScenesMap(dataroot=tiny_root, map_name=location)
        city = build_city(location, 0)
        x, y = city.xs[len(city.xs) // 2], city.ys[len(city.ys) // 2]  # two-lane roads meet here
        records = nmap.get_records_in_patch((x - 40, y - 40, x + 40, y + 40), nmap.non_geometric_layers)
        for layer in ("lane", "ped_crossing", "road_segment", "road_divider", "lane_divider", "drivable_area",
                      "walkway", "stop_line"):
            assert records[layer], layer
        geoms = dict(nmap.get_map_geom((x, y, 60.0, 30.0), 0.0, ["ped_crossing", "road_divider", "lane_divider"]))
        assert len(geoms["ped_crossing"]) >= 4
        # every drawn divider is in the map, vertex for vertex (to the millimetre), and nothing else is
        stored = [np.asarray(nmap.extract_line(r["line_token"]).coords) for r in nmap.road_divider]
        assert len(stored) == len(city.layers.road_dividers)
        for line in city.layers.road_dividers:
            assert min(np.abs(line - s).max() if s.shape == line.shape else np.inf for s in stored) < 1e-3
        # the arcline paths (Dubins curves) trace the lane centre lines the traffic drives on
        lanes = nmap.discretize_lanes(list(nmap.arcline_path_3), 0.5)
        for lane_token, poses in lanes.items():
            path = np.asarray(city.paths[lane_token].points, dtype=np.float64)
            poses = np.asarray(poses)[:, :2]
            assert _distance_to_polyline(poses, path).max() < 0.05, lane_token
            assert np.linalg.norm(poses[-1] - path[-1]) < 0.5


def _distance_to_polyline(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance (m) of each point (n, 2) to the polyline ``line`` (m, 2): to the nearest point of its segments."""
    start, seg = line[:-1], np.diff(line, axis=0)
    rel = points[:, None] - start[None]  # (n, m-1, 2)
    t = np.clip((rel * seg[None]).sum(-1) / np.maximum((seg ** 2).sum(-1), 1e-12)[None], 0.0, 1.0)
    return np.linalg.norm(rel - t[..., None] * seg[None], axis=-1).min(axis=1)


def test_distance_to_polyline_is_to_the_segments_not_the_vertices():
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    points = np.array([[5.0, 2.0], [12.0, 5.0], [-3.0, -4.0], [10.0, 10.0]])
    assert np.allclose(_distance_to_polyline(points, line), [2.0, 2.0, 5.0, 0.0])


def test_can_bus_messages_for_every_scene(tiny_root, tiny_nusc):
    from nuscenes.can_bus.can_bus_api import NuScenesCanBus

    can = NuScenesCanBus(dataroot=tiny_root)
    for scene in tiny_nusc.scene:
        for message in can.can_messages + ["route", "meta"]:
            assert len(can.get_messages(scene["name"], message)) > 0, message
        poses = can.get_messages(scene["name"], "pose")
        utimes = np.array([m["utime"] for m in poses])
        sample = tiny_nusc.get("sample", scene["first_sample_token"])
        sd = tiny_nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        ego = tiny_nusc.get("ego_pose", sd["ego_pose_token"])
        nearest = poses[int(np.argmin(np.abs(utimes - ego["timestamp"])))]
        assert np.allclose(nearest["pos"][:2], ego["translation"][:2], atol=0.3)
        assert abs(np.mean(np.diff(utimes)) - 2e4) < 1e3  # 50 Hz


def test_command_rule_on_ego_poses(tiny_nusc):
    from ddeval.data.infos import driving_commands

    straight = np.stack([np.eye(4)] * 7)
    straight[:, 1, 3] = np.arange(7) * 5.0  # lidar frame = ego here: y forward
    assert driving_commands(list(straight))[0] == "straight"
    right = straight.copy()
    right[6, 0, 3] = 2.0
    assert driving_commands(list(right))[0] == "right"
    left = straight.copy()
    left[6, 0, 3] = -2.0
    assert driving_commands(list(left))[0] == "left"


@pytest.mark.parametrize("seed", [0])
def test_generation_is_deterministic(tmp_path, seed):
    import hashlib

    from ddeval.synthetic.generate import Preset, make_synthetic

    preset = Preset((("scene-0061", "singapore-onenorth", 3),), sweeps=1)

    def digest(root: str) -> str:
        h = hashlib.sha256()
        for d, _, files in sorted(os.walk(root)):
            for f in sorted(files):
                if f != "synthetic_summary.json":
                    h.update(f.encode())
                    h.update(open(os.path.join(d, f), "rb").read())
        return h.hexdigest()

    def annotations(root: str) -> bytes:
        return open(os.path.join(root, preset.version, "sample_annotation.json"), "rb").read()

    a = make_synthetic(str(tmp_path / "a"), preset, seed, (160, 90), workers=1, progress=False)
    b = make_synthetic(str(tmp_path / "b"), preset, seed, (160, 90), workers=1, progress=False)
    # another seed: another world, seen in its annotations (no JPEGs needed for that)
    c = make_synthetic(str(tmp_path / "c"), preset, seed + 1, (160, 90), workers=1, progress=False, images=False)
    assert digest(a["path"]) == digest(b["path"])
    assert annotations(a["path"]) != annotations(c["path"])


def test_a_scene_is_redrawn_until_left_and_right_each_reach_the_share(monkeypatch):
    """`drive_scene`'s rule, on scripted draws: attempt k draws with seed + 100003 k; the first draw whose left and
    right commands each cover `min_share` of its keyframes is kept; after `attempts` draws, the most balanced
    (the first of equals); `min_share` 0 keeps the first draw. The rule at work on the real mini preset, with its
    share over all 404 keyframes, is `test_synthetic_seeds.py::test_every_mini_scene_drives` (by hand:
    `DDEVAL_DRIVE_SEEDS=N`; seeds 0-5 passed on 2026-12-24); every make-synthetic prints and records its command mix."""
    import dataclasses

    from ddeval.synthetic import scene as scene_mod
    from ddeval.synthetic.generate import scene_spec

    spec = scene_spec(PRESETS["mini"], 0, 0)
    draws = {0: ["left"] * 2 + ["straight"] * 8,  # share 0
             1: ["left"] * 2 + ["right"] * 1 + ["straight"] * 7,  # 0.1
             2: ["left"] * 1 + ["right"] * 1 + ["straight"] * 8,  # 0.1, not more balanced than attempt 1
             3: ["left"] * 3 + ["right"] * 2 + ["straight"] * 5}  # 0.2
    seeds = []

    class Drawn:
        def __init__(self, attempt: int):
            self.attempt = attempt

        def keyframe_commands(self):
            return draws[self.attempt]

    def build(city, s):
        seeds.append(s.seed)
        assert dataclasses.replace(s, seed=spec.seed) == spec  # only the seed changes
        return Drawn((s.seed - spec.seed) // 100_003)

    monkeypatch.setattr(scene_mod, "build_scene", build)
    assert scene_mod.drive_scene(None, spec, 0.15).attempt == 3
    assert seeds == [spec.seed + 100_003 * k for k in range(4)]
    seeds.clear()
    assert scene_mod.drive_scene(None, spec, 0.15, attempts=3).attempt == 1 and len(seeds) == 3
    seeds.clear()
    assert scene_mod.drive_scene(None, spec, 0.0).attempt == 0 and seeds == [spec.seed]


def test_map_node_tokens_are_the_shared_token_of_their_key():
    """map_expansion builds the node tokens' repr once per ring: they must stay `token(location, "node", key, k)`."""
    from ddeval.synthetic.map_expansion import _Builder
    from ddeval.synthetic.tokens import token

    builder = _Builder("boston-seaport")
    key = ("poly", ("rs", "road-3"), 2)
    tokens = builder.nodes(np.array([[0.0, 1.0], [2.5, -3.25], [1e-7, 4.0]]), key)
    assert tokens == [token("boston-seaport", "node", key, k) for k in range(3)]
    assert [(n["x"], n["y"]) for n in builder.node] == [(0.0, 1.0), (2.5, -3.25), (0.0, 4.0)]
