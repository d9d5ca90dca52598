"""Image transforms, camera matrices and targets of ddeval.data, against hand computations (no dataset needed)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from PIL import Image
from shapely.geometry import LineString

from ddeval.data import targets as T
from ddeval.data.transforms import (AugRanges, ImageAug, lidar_to_camera, normalize_image, photometric_distortion,
                                    preprocess_test_image, project_points, resize_crop_flip_rotate)


def test_test_time_augmentation_matches_the_reference_numbers():
    aug = AugRanges().test_aug()  # 1600 x 900 -> 704 x 256
    assert aug.resize == pytest.approx(0.44) and aug.resize_wh == (704, 396) and aug.crop == (0, 140, 704, 396)
    a = aug.matrix()
    expected = np.eye(4)
    expected[0, 0] = expected[1, 1] = 0.44
    expected[1, 2] = -140.0  # the translation acts on [u d, v d, d]
    np.testing.assert_allclose(a, expected, atol=1e-12)
    small = AugRanges(final_wh=(352, 128)).test_aug()
    assert small.resize == pytest.approx(0.22) and small.resize_wh == (352, 198) and small.crop == (0, 70, 352, 198)
    assert AugRanges(final_wh=(352, 128)).train_resize_lim() == pytest.approx((0.20, 0.235))
    assert AugRanges().train_resize_lim() == pytest.approx((0.40, 0.47))


def test_exact_normalisation_of_a_tiny_image(tmp_path):
    rng = np.random.default_rng(3)
    bgr = rng.integers(0, 256, size=(18, 32, 3), dtype=np.uint8)
    path = str(tmp_path / "cam.png")  # lossless, so decoding is exact
    cv2.imwrite(path, bgr)
    ranges = AugRanges(final_wh=(16, 6), src_wh=(32, 18))  # resize 0.5 -> 16 x 9, keep rows 3..8
    out = preprocess_test_image(path, ranges)
    # the same steps, independently: Pillow bicubic on the BGR array, crop rows, BGR -> RGB, float64 mean/std
    resized = np.asarray(Image.fromarray(bgr).resize((16, 9), Image.BICUBIC), dtype=np.float64)[3:9]
    rgb = resized[..., ::-1]
    mean, std = np.array([123.675, 116.28, 103.53]), np.array([58.395, 57.12, 57.375])
    expected = ((rgb - mean) / std).transpose(2, 0, 1)
    assert out.dtype == np.float32 and out.shape == (3, 6, 16)
    np.testing.assert_allclose(out, expected, rtol=0, atol=1e-5)


def test_geometric_transform_moves_a_pixel_where_the_matrix_says():
    src = np.zeros((60, 100, 3), dtype=np.uint8)
    u0, v0 = 62, 22
    src[v0 - 1:v0 + 2, u0 - 1:u0 + 2] = 255  # a 3 x 3 blob centred on pixel (u0, v0)
    for flip, rot in [(False, 0.0), (True, 0.0), (False, 30.0), (True, -20.0)]:
        aug = ImageAug(1.0, (100, 60), (10, 5, 90, 45), flip, rot)  # no resampling: resize factor 1
        out = resize_crop_flip_rotate(src, aug)
        assert out.shape == (40, 80, 3)
        u, v, _ = aug.matrix()[:3, :3] @ np.array([u0 + 0.5, v0 + 0.5, 1.0])  # pixel centre
        vs, us = np.nonzero(out[..., 0] > 0)
        assert 5 <= len(us) <= 13, (flip, rot)
        assert abs(us.mean() + 0.5 - u) < 0.5 and abs(vs.mean() + 0.5 - v) < 0.5, (flip, rot, u, v)
        if rot == 0.0:
            assert (us.min() + 1, vs.min() + 1) == (int(np.floor(u)), int(np.floor(v)))


def test_flip_mirrors_projected_points():
    k = np.array([[400.0, 0, 400.0], [0, 400.0, 225.0], [0, 0, 1]])
    l2c = lidar_to_camera(np.eye(3), np.zeros(3))
    l2i = np.eye(4)
    l2i[:3, :3] = k
    l2i = l2i @ l2c
    pts = np.array([[1.0, 0.5, 10.0], [-3.0, 1.0, 20.0], [0.2, -0.4, 5.0]])
    base = dict(resize=0.88, resize_wh=(704, 396), crop=(0, 140, 704, 396))
    uv, d = project_points(ImageAug(**base).matrix() @ l2i, pts)
    uv_f, d_f = project_points(ImageAug(**base, flip=True).matrix() @ l2i, pts)
    np.testing.assert_allclose(uv_f[:, 0], 704 - uv[:, 0], atol=1e-9)
    np.testing.assert_allclose(uv_f[:, 1], uv[:, 1], atol=1e-9)
    np.testing.assert_allclose(d_f, d)
    # mirrored pixel index = W - 1 - index
    np.testing.assert_array_equal(np.floor(uv_f[:, 0]), 703 - np.floor(uv[:, 0]))


def test_photometric_distortion_is_seeded():
    img = np.random.default_rng(0).uniform(0, 255, (8, 10, 3)).astype(np.float32)
    a = photometric_distortion(img, np.random.default_rng(5))
    b = photometric_distortion(img, np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    outs = [photometric_distortion(img, np.random.default_rng(s)) for s in range(8)]
    assert any(not np.allclose(o, img, atol=1e-3) for o in outs)
    assert sum(np.array_equal(outs[0], o) for o in outs) == 1
    assert img.dtype == np.float32 and a.dtype == np.float32


def test_normalize_image_uses_rgb_statistics():
    bgr = np.zeros((1, 1, 3), dtype=np.float32)
    bgr[0, 0] = [10.0, 20.0, 30.0]  # B, G, R
    out = normalize_image(bgr)
    np.testing.assert_allclose(out[0, 0], [(30 - 123.675) / 58.395, (20 - 116.28) / 57.12, (10 - 103.53) / 57.375],
                               rtol=1e-6)


# ------------------------------------------------------------------------------------------------------------ map


def test_resample_matches_shapely_interpolate():
    line = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 4.0], [3.0, 10.0], [-1.0, 10.0]])
    got = T.resample_polyline(line, 20)
    ls = LineString(line)
    want = np.array([ls.interpolate(d).coords[0] for d in np.linspace(0, ls.length, 20)])
    np.testing.assert_allclose(got, want, atol=1e-9)
    np.testing.assert_allclose(T.resample_polyline(np.array([[1.0, 2.0], [1.0, 2.0]]), 5), [[1.0, 2.0]] * 5)


def test_permutations_of_closed_and_open_polylines():
    square = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0], [0.0, 0.0]])
    labels, pts = T.map_targets({1: [np.array([[0.0, 0.0], [0.0, 19.0]])], 0: [square], 2: []})
    assert labels.tolist() == [1, 0] and pts.shape == (2, 38, 20, 2) and pts.dtype == np.float32
    open_ = pts[0]
    np.testing.assert_allclose(open_[0, :, 1], np.arange(20.0))
    np.testing.assert_allclose(open_[1], open_[0][::-1])
    assert np.all(open_[2:] == 1e5)
    closed = pts[1]
    ring = T.resample_polyline(square, 20)[:-1]
    for k in range(19):
        np.testing.assert_allclose(closed[k, :-1], np.roll(ring, k, axis=0), atol=1e-6)
        np.testing.assert_allclose(closed[19 + k, :-1], np.roll(ring[::-1], k, axis=0), atol=1e-6)
    np.testing.assert_allclose(closed[:, -1], closed[:, 0])  # every permutation is re-closed
    assert len({tuple(np.round(r[0], 4)) for r in closed[:19]}) == 19
    empty_labels, empty = T.map_targets({1: [], 0: [], 2: []})
    assert empty.shape == (0, 38, 20, 2) and empty_labels.shape == (0,)


# ---------------------------------------------------------------------------------------------- boxes and futures


def _info(**over):
    boxes = np.array([
        [10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 3.5],      # car, kept, yaw wrapped
        [33.0, 44.0, 0.0, 4.0, 2.0, 1.5, 0.0],     # exactly 55 m: kept (inclusive)
        [33.0, 44.1, 0.0, 4.0, 2.0, 1.5, 0.0],     # beyond 55 m
        [1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 0.0],       # unmapped name
        [2.0, 2.0, 0.0, 1.0, 1.0, 1.0, -4.0],      # no lidar point
        [-5.0, 3.0, 0.0, 0.5, 0.5, 1.8, -1.0],     # pedestrian, NaN velocity
    ])
    n = len(boxes)
    fut = np.zeros((n, 12, 2), np.float32)
    fut[:, :3] = [[1.0, 0.5], [1.0, 0.5], [1.0, 0.5]]
    info = {
        "token": "t", "scene_token": "s", "timestamp": 1_533_000_000_123_456,
        "gt_boxes": boxes,
        "gt_names": np.array(["car", "truck", "car", "animal", "bus", "pedestrian"]),
        "gt_velocity": np.array([[1.0, 2.0], [0, 0], [0, 0], [0, 0], [0, 0], [np.nan, np.nan]]),
        "num_lidar_pts": np.array([5, 1, 3, 2, 0, 7]),
        "instance_inds": [10, 11, 12, 13, 14, 15],
        "gt_agent_fut_trajs": fut, "gt_agent_fut_masks": (np.arange(12) < 3)[None].repeat(n, 0).astype(np.float32),
        "gt_ego_fut_trajs": np.array([[0.1, 3.0]] * 6, np.float32), "gt_ego_fut_masks": np.ones(6, np.float32),
        "gt_ego_fut_cmd": np.array([0, 1, 0], np.float32), "ego_status": np.arange(10, dtype=np.float32),
    }
    info.update(over)
    return info


def test_detection_filters_wrap_and_align():
    det = T.detection_targets(_info())
    assert det["labels"].tolist() == [0, 1, 8]
    assert det["instance_ids"].tolist() == [10, 11, 15]
    assert det["boxes"].shape == (3, 9)
    assert det["boxes"][0, 6] == pytest.approx(3.5 - 2 * np.pi)
    np.testing.assert_allclose(det["boxes"][:, 7:], [[1.0, 2.0], [0, 0], [0, 0]])  # NaN -> 0
    # absolute agent futures = centre + cumsum(offsets); past the mask they stay at the last position
    np.testing.assert_allclose(det["agent_fut_trajs"][0, :4], [[11.0, 0.5], [12.0, 1.0], [13.0, 1.5], [13.0, 1.5]])
    np.testing.assert_allclose(det["agent_fut_trajs"][2, 0], [-4.0, 3.5])
    assert det["agent_fut_masks"].shape == (3, 12)
    assert np.all(T.wrap_yaw(np.linspace(-10, 10, 101)) >= -np.pi)
    assert np.all(T.wrap_yaw(np.linspace(-10, 10, 101)) < np.pi)


def test_ego_targets_are_absolute_waypoints():
    ego = T.ego_targets(_info())
    np.testing.assert_allclose(ego["fut_trajs"], np.cumsum(np.array([[0.1, 3.0]] * 6), axis=0), rtol=1e-6)
    assert ego["command"] == 1 and ego["ego_status"].shape == (10,) and ego["fut_masks"].sum() == 6


def test_future_boxes_stop_at_scene_end_and_move_frames():
    ident = dict(lidar2ego_translation=[0, 0, 0], lidar2ego_rotation=[1, 0, 0, 0], ego2global_rotation=[1, 0, 0, 0])
    mk = lambda ts, x, scene: _info(timestamp=ts, scene_token=scene, ego2global_translation=[x, 0, 0], **ident)  # noqa
    infos = [mk(0, 0.0, "a"), mk(1, 2.0, "a"), mk(2, 4.0, "b")]
    fb = T.future_boxes(infos, 0)
    assert len(fb) == 1  # the next info is of another scene
    assert fb[0].shape == (5, 7)  # num_lidar_pts > 0, any class, no range filter
    np.testing.assert_allclose(fb[0][0, :3], [12.0, 0.0, 0.0])  # 2 m further along global x


def test_depth_maps_nearest_point_wins():
    proj = np.eye(4)
    proj[:3, :3] = [[10.0, 0, 8.0], [0, 10.0, 4.0], [0, 0, 1.0]]
    pts = np.array([
        [0.0, 0.0, 5.0],      # u = 8, v = 4
        [0.05, 0.0, 2.0],     # u = 8.25 -> 8, v = 4: same pixel, nearer
        [0.0, 0.0, 100.0],    # u = 8, v = 4 as well, farther; clipped anyway
        [-0.79, -0.39, 1.0],  # u = 0.1 -> 0, v = 0.1 -> 0
        [0.0, 0.0, -3.0],     # behind the camera
        [5.0, 0.0, 1.0],      # u = 58, outside
    ])
    d4, d2 = T.depth_maps(pts, proj[None], (8, 16), downsample=(1, 2))
    assert d4.shape == (1, 8, 16) and d2.shape == (1, 4, 8)
    assert d4[0, 4, 8] == pytest.approx(2.0) and d4[0, 0, 0] == pytest.approx(1.0)
    assert (d4 > 0).sum() == 2 and np.all(d4[d4 <= 0] == -1)
    assert d2[0, 2, 4] == pytest.approx(2.0) and d2[0, 0, 0] == pytest.approx(1.0)
    far = T.depth_maps(np.array([[0.0, 0.0, 100.0]]), proj[None], (8, 16), downsample=(1,))[0]
    assert far[0, 4, 8] == pytest.approx(60.0)
