"""Known answers for the synthetic lidar: ranges, the lidar frame, and devkit-exact point counts."""
import numpy as np
import pytest
from nuscenes.utils.data_classes import Box
from nuscenes.utils.geometry_utils import points_in_box
from pyquaternion import Quaternion

from ddeval.synthetic.lidar import (
    HDL32E_ELEVATIONS_DEG,
    cast_lidar,
    count_points_in_boxes,
)
from ddeval.synthetic.primitives import Cuboids


def pose(yaw=0.0, t=(0.0, 0.0, 0.0), pitch=0.0):
    q = Quaternion(axis=[0, 0, 1], angle=yaw) * Quaternion(axis=[0, 1, 0], angle=pitch)
    T = np.eye(4)
    T[:3, :3] = q.rotation_matrix
    T[:3, 3] = t
    return T


# nuScenes LIDAR_TOP calibration (lidar -> ego) composed with an ego pose (ego -> global), slightly pitched.
LIDAR2EGO = pose(-np.pi / 2, (0.94, 0.0, 1.84))
EGO2GLOBAL = pose(0.7, (412.0, 1105.0, 0.0), pitch=0.01)
LIDAR2GLOBAL = EGO2GLOBAL @ LIDAR2EGO


def boxes(rows, ego2global=EGO2GLOBAL):
    """rows: (category, x, y, yaw, w, l, h) in the ego frame (x forward, y left); boxes stand on z = 0."""
    a = np.array([r[1:] for r in rows], float).reshape(-1, 6)
    xy = a[:, :2] @ ego2global[:2, :2].T + ego2global[:2, 3]
    yaw0 = np.arctan2(ego2global[1, 0], ego2global[0, 0])
    centre = np.concatenate([xy, a[:, 5:6] / 2], axis=1)
    return Cuboids(centre, a[:, 3:6], a[:, 2] + yaw0, [r[0] for r in rows], np.arange(len(rows)))


SCENE = [
    ("vehicle.car", 10.0, 0.0, 0.0, 1.9, 4.5, 1.6),
    ("vehicle.truck", 25.0, 3.5, 0.1, 2.5, 8.0, 3.2),
    ("human.pedestrian.adult", 6.0, -4.0, 1.0, 0.6, 0.7, 1.75),
    ("vehicle.bicycle", 6.2, -4.0, 1.0, 0.6, 1.8, 1.3),  # overlaps the pedestrian (a cyclist)
    ("movable_object.trafficcone", 4.0, 3.0, 0.0, 0.4, 0.4, 0.75),
    ("vehicle.bus.rigid", -15.0, -3.5, 0.0, 2.9, 11.0, 3.4),
    ("vehicle.car", 90.0, 0.0, 0.0, 1.9, 4.5, 1.6),  # beyond max range
]


def devkit_box_in_lidar(cub, k, lidar2global):
    """The annotation moved into the lidar frame the way the devkit's get_sample_data does it."""
    box = Box(cub.center[k], cub.wlh[k], Quaternion(axis=[0, 0, 1], angle=cub.yaw[k]))
    box.translate(-lidar2global[:3, 3])
    box.rotate(Quaternion(matrix=lidar2global[:3, :3]).inverse)
    return box


@pytest.fixture(scope="module")
def scan():
    cub = boxes(SCENE)
    pts, hit = cast_lidar(cub, LIDAR2GLOBAL, np.random.default_rng(0))
    return cub, pts, hit


def test_output_types(scan):
    _, pts, hit = scan
    assert pts.dtype == np.float32 and pts.ndim == 2 and pts.shape[1] == 5
    assert hit.dtype == np.int64 and hit.shape == (len(pts),)
    assert 15000 < len(pts) < 32000
    assert pts[:, 3].min() >= 0 and pts[:, 3].max() <= 255
    assert set(np.unique(pts[:, 4]).astype(int)) <= set(range(32))
    assert np.linalg.norm(pts[:, :3], axis=1).max() <= 70.0 + 0.1


def test_ray_straight_down_hits_the_ground_at_the_sensor_height():
    T = pose(0.3, (5.0, -2.0, 1.84))
    pts, hit = cast_lidar(None, T, np.random.default_rng(0), n_azimuth=8, elevations_deg=np.array([-90.0, -30.0]),
                          range_noise_std=0.0, dropout=0.0)
    assert (hit == -1).all() and len(pts) == 16
    down = pts[pts[:, 4] == 0]
    np.testing.assert_allclose(down[:, :3], np.tile([0.0, 0.0, -1.84], (8, 1)), atol=1e-6)
    slant = pts[pts[:, 4] == 1]
    np.testing.assert_allclose(np.linalg.norm(slant[:, :3], axis=1), 1.84 / np.sin(np.deg2rad(30.0)), rtol=1e-6)
    np.testing.assert_allclose(slant[:, 2], -1.84, atol=1e-6)


def test_forward_beam_hits_the_box_face_at_the_right_range():
    # level lidar 1 m above the ground, axes = global axes; box face 10 m ahead along +y
    T = pose(0.0, (0.0, 0.0, 1.0))
    cub = Cuboids(np.array([[0.0, 12.0, 1.0]]), np.array([[2.0, 4.0, 2.0]]), np.array([np.pi / 2]),
                  ["vehicle.car"], np.array([0]))  # length along global +y: near face at y = 10
    pts, hit = cast_lidar(cub, T, np.random.default_rng(0), n_azimuth=4, elevations_deg=np.array([0.0]),
                          range_noise_std=0.0, dropout=0.0, random_phase=False)
    assert len(pts) == 1 and hit[0] == 0  # the 3 other beams (+x, -y, -x) see nothing
    np.testing.assert_allclose(pts[0, :3], [0.0, 10.02, 0.0], atol=1e-5)  # 2 cm inside the box


def test_hits_equal_devkit_points_in_box(scan):
    cub, pts, hit = scan
    assert (hit >= 0).sum() > 500
    for k in range(len(cub)):
        mask = points_in_box(devkit_box_in_lidar(cub, k, LIDAR2GLOBAL), pts[:, :3].T)
        assert np.array_equal(mask, hit == k), k
    counts = count_points_in_boxes(pts, cub, LIDAR2GLOBAL)
    assert np.array_equal(counts, np.bincount(hit[hit >= 0], minlength=len(cub)))
    assert counts[0] > 100 and counts[2] + counts[3] > 0 and counts[4] > 0 and counts[6] == 0


def test_no_ground_point_inside_any_box(scan):
    cub, pts, hit = scan
    ground = pts[hit == -1, :3].T
    for k in range(len(cub)):
        assert not points_in_box(devkit_box_in_lidar(cub, k, LIDAR2GLOBAL), ground).any()


def test_points_are_in_the_lidar_frame(scan):
    cub, pts, hit = scan
    glob = pts[:, :3].astype(np.float64) @ LIDAR2GLOBAL[:3, :3].T + LIDAR2GLOBAL[:3, 3]
    assert np.abs(glob[hit == -1, 2]).max() < 0.08  # ground returns lie on z = 0 (1 cm noise)
    for k in range(len(cub)):
        box = Box(cub.center[k], cub.wlh[k], Quaternion(axis=[0, 0, 1], angle=cub.yaw[k]))
        assert points_in_box(box, glob[hit == k].T).all()
    # the car 10 m ahead of the ego is straight ahead of the lidar: +y, small x
    car = pts[hit == 0]
    assert np.all(car[:, 1] > 10.0 - 2.25 - 0.94 - 0.01) and np.abs(car[:, 0]).max() < 1.0
    # rings: lowest beam first
    ring0 = pts[pts[:, 4] == 0, :3]
    el = np.degrees(np.arctan2(ring0[:, 2], np.hypot(ring0[:, 0], ring0[:, 1])))
    np.testing.assert_allclose(np.median(el), HDL32E_ELEVATIONS_DEG[0], atol=0.1)


def test_deterministic_for_a_seed():
    cub = boxes(SCENE)
    a = cast_lidar(cub, LIDAR2GLOBAL, np.random.default_rng(5))
    b = cast_lidar(cub, LIDAR2GLOBAL, np.random.default_rng(5))
    c = cast_lidar(cub, LIDAR2GLOBAL, np.random.default_rng(6))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert a[0].shape != c[0].shape or not np.array_equal(a[0], c[0])
