"""BEV-Planner's road-boundary GT (ddeval.data.bevplanner_map): hand-built map patches with known answers, the
empty-map fallback, and the synthetic dataset against an independent devkit computation."""
from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from shapely import affinity, ops
from shapely.geometry import LinearRing, box

from ddeval.data import bevplanner_map as bm
from ddeval.data.map_vectors import LocationMap


def _map(roads=(), dividers=()) -> dict:
    """A map-expansion dict with ``roads`` (road_segment polygons) and ``dividers`` (lane_divider lines)."""
    data = {"node": [], "line": [], "polygon": [], "lane_divider": [], "road_divider": [], "ped_crossing": [],
            "road_segment": [], "lane": []}

    def node(x: float, y: float) -> str:
        data["node"].append({"token": f"n{len(data['node'])}", "x": float(x), "y": float(y)})
        return data["node"][-1]["token"]

    for pts in roads:
        tok = f"p{len(data['polygon'])}"
        data["polygon"].append({"token": tok, "exterior_node_tokens": [node(*p) for p in pts], "holes": []})
        data["road_segment"].append({"token": f"r{tok}", "polygon_token": tok})
    for pts in dividers:
        tok = f"l{len(data['line'])}"
        data["line"].append({"token": tok, "node_tokens": [node(*p) for p in pts]})
        data["lane_divider"].append({"token": f"d{tok}", "line_token": tok})
    return data


def _road(cx: float, cy: float, deg: float, half_len: float = 200.0, half_width: float = 5.0) -> np.ndarray:
    """Corners of a straight road (rectangle) centred at (cx, cy), its length along ``deg``."""
    a = math.radians(deg)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    local = np.array([[-half_len, -half_width], [half_len, -half_width], [half_len, half_width],
                      [-half_len, half_width]])
    return local @ rot.T + [cx, cy]


def _yaw_quat(deg: float) -> list:
    return [math.cos(math.radians(deg) / 2), 0.0, 0.0, math.sin(math.radians(deg) / 2)]


def _straight_road_answer() -> list:
    """A 10 m wide road through the ego along its heading: the two edges y = +5 (left to right: drivable area on
    the right) and y = -5 (right to left), clipped to |x| <= 51.0, 20 points evenly spaced."""
    x = np.linspace(-51.0, 51.0, 20)
    return [np.stack([x, np.full(20, 5.0)], -1), np.stack([x[::-1], np.full(20, -5.0)], -1)]


def _sorted_by_y(lines: list) -> list:
    return sorted(lines, key=lambda p: -float(np.mean(p[:, 1])))


def test_straight_road_gives_two_edges_in_the_ego_frame():
    """Ego at (300.25, 200.75) heading 30 deg on a road along 30 deg: BEV-Planner's ROI (102.4 m along x, 50 m along
    y, ego frame) clipped 0.2 m inside gives the two road edges from x = -51 to 51, 20 float32 points each."""
    maps = {"boston-seaport": LocationMap.from_json(_map([_road(300.25, 200.75, 30.0)]), "boston-seaport")}
    lines, fallback = bm.sample_boundaries(maps.__getitem__, "boston-seaport", [300.25, 200.75, 0.0],
                                           _yaw_quat(30.0))
    assert fallback is False and len(lines) == 2
    for got, want in zip(_sorted_by_y(lines), _straight_road_answer()):
        assert got.dtype == np.float32 and got.shape == (20, 2)
        np.testing.assert_allclose(got, want, atol=1e-4)  # float32 pose rounding: ~1e-5 m at 51 m


def test_roi_is_102_4_by_50_metres_and_not_sparsedrives():
    """A road 20 m to the side along the heading: outside SparseDrive's 30 m wide lidar ROI, inside BEV-Planner's
    50 m wide ego ROI (its near edge at y = 15 m); a road 30 m to the side is outside both."""
    maps = {"boston-seaport": LocationMap.from_json(_map([_road(0.0, 20.0, 0.0), _road(0.0, -40.0, 0.0)]),
                                                    "boston-seaport")}
    lines, _ = bm.sample_boundaries(maps.__getitem__, "boston-seaport", [0.0, 0.0, 0.0], _yaw_quat(0.0))
    assert len(lines) == 1  # the lower edge of the road, right to left (clockwise: drivable area on the right)
    np.testing.assert_allclose(lines[0], np.stack([np.linspace(51, -51, 20), np.full(20, 15.0)], -1), atol=1e-5)
    assert maps["boston-seaport"].annos(0.0, 0.0, math.pi / 2)[2] == []  # SparseDrive: lidar frame, |x| <= 15 m


def test_empty_patch_takes_the_fallback_pose_of_boston_seaport():
    """No divider, crossing or boundary in the patch: BEV-Planner draws the boundaries of its fixed pose in
    boston-seaport (1178.1282, 1140.1135, 143.6049566307475 deg) instead."""
    loc, fx, fy, fdeg = bm.FALLBACK_POSE
    maps = {"singapore-onenorth": LocationMap.from_json(_map([_road(5000.0, 5000.0, 0.0)]), "singapore-onenorth"),
            loc: LocationMap.from_json(_map([_road(fx, fy, fdeg)]), loc)}
    lines, fallback = bm.sample_boundaries(maps.__getitem__, "singapore-onenorth", [0.0, 0.0, 0.0], _yaw_quat(0.0))
    assert fallback is True and len(lines) == 2
    for got, want in zip(_sorted_by_y(lines), _straight_road_answer()):
        np.testing.assert_allclose(got, want, atol=1e-5)
    # a divider in the patch is a map element: no fallback, and no boundary
    maps["singapore-onenorth"] = LocationMap.from_json(_map(dividers=[[(-10.0, 3.0), (10.0, 3.0)]]),
                                                       "singapore-onenorth")
    assert bm.sample_boundaries(maps.__getitem__, "singapore-onenorth", [0.0, 0.0, 0.0], _yaw_quat(0.0)) == ([],
                                                                                                         False)


def test_map_pose_follows_the_float32_ego_pose():
    """Centre: the float32-rounded translation; heading: atan2 of the float32 rotation matrix, in degrees."""
    x, y, deg = bm.map_pose([1178.1282123, 1140.1135456, 0.0], _yaw_quat(143.6))
    assert (x, y) == (float(np.float32(1178.1282123)), float(np.float32(1140.1135456)))
    assert x != 1178.1282123 and deg == pytest.approx(143.6, abs=1e-5)


def test_resample_line_is_evenly_spaced_and_keeps_the_ends():
    line = shapely.LineString([(0.0, 0.0), (10.0, 0.0), (10.0, 9.0)])  # length 19: points every 1 m
    pts = bm.resample_line(line)
    assert pts.dtype == np.float32 and pts.shape == (20, 2)
    np.testing.assert_allclose(pts[[0, 10, 11, 19]], [[0, 0], [10, 0], [10, 1], [10, 9]], atol=1e-6)


# ------------------------------------------------------------------ the synthetic dataset, devkit route
def _devkit_boundaries(nmap, explorer, x: float, y: float, deg: float) -> list:
    """BEV-Planner's boundary polylines from the devkit map API directly (every record, shapely affinity), as an
    independent check of ddeval's STRtree / vectorised route."""
    patch = explorer.get_patch_coord((x, y, 50.0, 102.4), deg)
    unions = []
    for layer in ("road_segment", "lane"):
        parts = []
        for rec in getattr(nmap, layer):
            poly = nmap.extract_polygon(rec["polygon_token"])
            if not poly.is_valid:
                continue
            clip = poly.intersection(patch)
            if not clip.is_empty:
                clip = affinity.rotate(clip, -deg, origin=(x, y), use_radians=False)
                parts.append(affinity.affine_transform(clip, [1.0, 0.0, 0.0, 1.0, -x, -y]))
        unions.append(ops.unary_union(parts))
    polygons = [p for p in shapely.get_parts(ops.unary_union(unions)) if p.geom_type == "Polygon"]
    roi = box(-51.2 + 0.2, -25.0 + 0.2, 51.2 - 0.2, 25.0 - 0.2)
    rings = [(p.exterior, False) for p in polygons] + [(r, True) for p in polygons for r in p.interiors]
    out = []
    for ring, ccw in rings:
        if ring.is_ccw != ccw:
            ring = LinearRing(list(ring.coords)[::-1])
        cut = ring.intersection(roi)
        if cut.geom_type == "MultiLineString":
            cut = ops.linemerge(cut)
        for line in shapely.get_parts(cut):
            if line.geom_type == "LineString" and not line.is_empty:
                d = np.linspace(0, line.length, 20)
                out.append(shapely.get_coordinates(shapely.line_interpolate_point(line, d)).astype(np.float32))
    return out


def test_synthetic_dataset_matches_the_devkit_route(tiny_root, tmp_path):
    from nuscenes.map_expansion.map_api import NuScenesMap, NuScenesMapExplorer
    from nuscenes.nuscenes import NuScenes
    from pyquaternion import Quaternion

    from ddeval.data.convert import create_data
    from ddeval.data.gt_cache import load_gt_cache

    create_data(tiny_root, "v1.0-mini", str(tmp_path / "infos"), workers=1, progress=False)
    nusc = NuScenes(version="v1.0-mini", dataroot=tiny_root, verbose=False)
    maps = {}
    checked = lines = 0
    for split in ("train", "val"):
        cache = load_gt_cache(tmp_path / "infos", split)
        for i, tok in enumerate(cache.tokens):
            sample = nusc.get("sample", tok)
            location = nusc.get("log", nusc.get("scene", sample["scene_token"])["log_token"])["location"]
            if location not in maps:
                nmap = NuScenesMap(dataroot=tiny_root, map_name=location)
                maps[location] = (nmap, NuScenesMapExplorer(nmap))
            pose = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
            rot = Quaternion(pose["rotation"]).rotation_matrix.astype(np.float32)
            t = np.float32(pose["translation"][:2])
            deg = np.arctan2(float(rot[1, 0]), float(rot[0, 0])) / np.pi * 180
            want = _devkit_boundaries(*maps[location], float(t[0]), float(t[1]), float(deg))
            got = cache.bevplanner_boundaries(i)
            assert len(got) == len(want) and all(np.array_equal(a, b) for a, b in zip(got, want)), tok
            assert not cache[i].bevplanner_map_fallback
            checked += 1
            lines += len(got)
    assert checked == 20 and lines > 20
