"""Known answers for the synthetic camera: projection, occlusion, culling, ground markings, determinism."""
import numpy as np
import pytest

from ddeval.synthetic.camera import (
    GROUND_COLOURS,
    PreparedGround,
    class_colour,
    clip_polygon,
    prepare_ground,
    render_camera,
    zebra_stripes,
)
from ddeval.synthetic.primitives import Cuboids, MapLayers

W, H = 480, 270
K = np.array([[378.0, 0.0, 240.0], [0.0, 378.0, 135.0], [0.0, 0.0, 1.0]])  # nuScenes-like fov, 0.3 scale
CAM_HEIGHT = 1.5


def forward_camera(x=0.0, y=0.0, yaw=0.0):
    """Camera at (x, y, CAM_HEIGHT) looking horizontally along global heading yaw (optical z)."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, 0] = [s, -c, 0.0]  # camera x (right)
    T[:3, 1] = [0.0, 0.0, -1.0]  # camera y (down)
    T[:3, 2] = [c, s, 0.0]  # camera z (forward)
    T[:3, 3] = [x, y, CAM_HEIGHT]
    return T


def project(T, p):
    pc = np.linalg.inv(T) @ np.append(p, 1.0)
    uv = K @ pc[:3]
    return uv[:2] / uv[2]


def boxes(rows):
    """rows: (category, x, y, yaw, w, l, h), boxes standing on the ground."""
    cat = [r[0] for r in rows]
    a = np.array([r[1:] for r in rows], float).reshape(-1, 6)
    centre = np.stack([a[:, 0], a[:, 1], a[:, 5] / 2], axis=1)
    return Cuboids(centre, a[:, 3:6], a[:, 2], cat, np.arange(len(rows)))


def flat_world():
    big = np.array([[-200.0, -200.0], [200.0, -200.0], [200.0, 200.0], [-200.0, 200.0]])
    return MapLayers(drivable=[big])


def render(ground, cub, T, seed=0, **kw):
    kw.setdefault("noise_std", 0.0)
    kw.setdefault("exposure_jitter", 0.0)
    return render_camera(ground, cub, K, T, W, H, np.random.default_rng(seed), **kw)


def ray_cast_index(cub, T, step=3):
    """Independent reference: nearest box along the ray through each pixel centre (slab method), (h, w)."""
    vs, us = np.mgrid[0:H:step, 0:W:step]
    d_c = np.stack([us.ravel(), vs.ravel(), np.ones(us.size)], 1) @ np.linalg.inv(K).T
    d_g = d_c @ T[:3, :3].T
    best = np.full(len(d_g), np.inf)
    idx = np.full(len(d_g), -1)
    for k in range(len(cub)):
        c, s = np.cos(cub.yaw[k]), np.sin(cub.yaw[k])
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        o = (T[:3, 3] - cub.center[k]) @ Rz
        d = d_g @ Rz
        d = np.where(np.abs(d) < 1e-12, 1e-12, d)
        half = cub.wlh[k, [1, 0, 2]] / 2
        t1, t2 = (-half - o) / d, (half - o) / d
        tn, tf = np.minimum(t1, t2).max(1), np.maximum(t1, t2).min(1)
        hit = (tn <= tf) & (tn > 0) & (tn < best)
        best[hit], idx[hit] = tn[hit], k
    return idx.reshape(us.shape), vs, us


@pytest.fixture(scope="module")
def ground():
    return prepare_ground(flat_world())


def test_shapes_and_dtypes(ground):
    cub = boxes([("vehicle.car", 12, 0, 0.3, 1.9, 4.5, 1.6)])
    rgb, idx = render(ground, cub, forward_camera(), noise_std=3.0, exposure_jitter=0.05)
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
    assert idx.shape == (H, W) and idx.dtype == np.int32
    assert set(np.unique(idx)) == {-1, 0}
    assert isinstance(ground, PreparedGround)


def test_box_centre_projects_onto_its_pixels(ground):
    T = forward_camera(5.0, -3.0, 0.4)
    cub = boxes([("vehicle.car", 5 + 14 * np.cos(0.4) + 1, -3 + 14 * np.sin(0.4), 1.0, 1.9, 4.5, 1.6),
                 ("human.pedestrian.adult", 5 + 9 * np.cos(0.1), -3 + 9 * np.sin(0.1), 0.0, 0.6, 0.7, 1.75)])
    _, idx = render(ground, cub, T)
    for k in range(len(cub)):
        c, s = np.cos(cub.yaw[k]), np.sin(cub.yaw[k])
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        u, v = project(T, cub.center[k])
        assert 0 <= u < W and 0 <= v < H
        assert idx[round(v), round(u)] == k
        # the painted silhouette spans exactly the projected corners (to a pixel)
        ys, xs = np.nonzero(idx == k)
        corners = np.array([project(T, cub.center[k] + R @ (np.array([sx, sy, sz]) * cub.wlh[k, [1, 0, 2]] / 2))
                            for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        assert abs(xs.min() - corners[:, 0].min()) <= 1.0 and abs(xs.max() - corners[:, 0].max()) <= 1.0
        assert abs(ys.min() - corners[:, 1].min()) <= 1.0 and abs(ys.max() - corners[:, 1].max()) <= 1.0


def test_nearer_box_occludes_farther_in_any_list_order(ground):
    T = forward_camera()
    near_box = ("vehicle.car", 10, 0.8, 0.0, 1.9, 4.5, 1.6)
    far_box = ("vehicle.truck", 20, -0.5, 0.0, 2.5, 8.0, 3.2)
    for rows, near_k, far_k in (([near_box, far_box], 0, 1), ([far_box, near_box], 1, 0)):
        _, idx = render(ground, boxes(rows), T)
        u, v = project(T, np.array([10 - 2.25, 0.8, 0.8]))  # centre of the near box's rear face
        assert idx[round(v), round(u)] == near_k
        u, v = project(T, np.array([20 - 4.0, -0.5, 2.8]))  # truck's rear face, above the car
        assert idx[round(v), round(u)] == far_k


def test_depth_buffer_agrees_with_ray_casting(ground):
    """A long truck seen obliquely next to a car: painter's order by centre distance would be wrong here."""
    T = forward_camera()
    cub = boxes([
        ("vehicle.truck", 14, 2.5, 0.35, 2.5, 16.0, 3.5),  # long, its near end is much closer than its centre
        ("vehicle.car", 11, 1.0, -0.2, 1.9, 4.5, 1.6),
        ("vehicle.bus.rigid", 30, -4.0, 1.2, 2.9, 11.0, 3.4),
        ("human.pedestrian.adult", 7, -0.8, 0.0, 0.6, 0.7, 1.8),
    ])
    _, idx = render(ground, cub, T)
    ref, vs, us = ray_cast_index(cub, T)
    got = idx[vs, us]
    # ignore the 1-px band along silhouettes, where pixel-centre rounding decides
    pad = np.pad(idx, 1, mode="edge")
    stable = np.ones_like(got, bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            stable &= pad[vs + 1 + dy, us + 1 + dx] == got
    assert stable.mean() > 0.9
    assert np.array_equal(got[stable], ref[stable])
    assert set(np.unique(got)) == {-1, 0, 1, 2, 3}


def test_box_behind_camera_paints_nothing(ground):
    T = forward_camera()
    rgb0, _ = render(ground, None, T, seed=3)
    cub = boxes([("vehicle.bus.rigid", -12, 0, 0.2, 2.9, 11.0, 3.4), ("vehicle.car", 0.5, 6.0, 0.0, 1.9, 4.5, 1.6)])
    rgb, idx = render(ground, cub, T, seed=3)
    assert (idx == -1).all()
    assert np.array_equal(rgb, rgb0)


def test_box_beyond_max_distance_is_culled(ground):
    cub = boxes([("vehicle.car", 90, 0, 0.0, 1.9, 4.5, 1.6)])
    _, idx = render(ground, cub, forward_camera())
    assert (idx == -1).all()
    _, idx = render(ground, cub, forward_camera(), max_distance=100.0)
    assert (idx == 0).any()


def test_ground_markings_land_where_the_pinhole_model_says():
    crossing = np.array([[12.0, -6.0], [16.0, -6.0], [16.0, 6.0], [12.0, 6.0]])  # across the view, 12..16 m
    layers = flat_world()
    layers.ped_crossings.append(crossing)
    layers.road_dividers.append(np.array([[17.0, -1.5], [60.0, -1.5]]))  # solid yellow, 1.5 m right
    layers.stop_lines.append(np.array([[10.0, -6.0], [10.4, -6.0], [10.4, 6.0], [10.0, 6.0]]))
    layers.lane_dividers.append(np.array([[0.0, 2.0], [60.0, 2.0]]))  # dashes at s = 1+8k .. 4+8k
    ground = prepare_ground(layers)
    T = forward_camera()
    rgb, idx = render(ground, None, T)
    assert (idx == -1).all()

    def colour_at(x, y):
        u, v = project(T, np.array([x, y, 0.0]))
        return rgb[round(v), round(u)]

    asphalt = np.array(GROUND_COLOURS["drivable"])
    stripes = zebra_stripes(crossing)
    assert len(stripes) == 12  # 12 m / (0.5 + 0.5)
    for bar in stripes[3:9]:
        cx, cy = bar.mean(axis=0)
        assert np.array_equal(colour_at(cx, cy), GROUND_COLOURS["crossing_stripes"])
        assert np.array_equal(colour_at(cx, cy + 0.5), asphalt)  # the gap between two bars
    assert np.array_equal(colour_at(10.2, 0.0), GROUND_COLOURS["stop_lines"])
    assert np.array_equal(colour_at(9.0, 0.0), asphalt)
    assert np.array_equal(colour_at(20.0, -1.5), GROUND_COLOURS["road_dividers"])
    assert np.array_equal(colour_at(20.0, -1.9), asphalt)
    assert np.array_equal(colour_at(2.5 + 8.0, 2.0), GROUND_COLOURS["lane_dashes"])  # inside a dash
    assert np.array_equal(colour_at(7.0, 2.0), asphalt)  # between dashes
    # sky above the horizon, ground below it
    assert rgb[0, W // 2, 2] > rgb[0, W // 2, 0] + 60
    assert np.array_equal(rgb[H - 1, W // 2], asphalt)


def test_class_colours_are_distinct():
    cats = ["vehicle.car", "vehicle.truck", "vehicle.bus.rigid", "human.pedestrian.adult", "vehicle.bicycle",
            "movable_object.barrier", "movable_object.trafficcone", "vehicle.motorcycle", "vehicle.trailer",
            "vehicle.construction"]
    cols = np.array([class_colour(c) for c in cats], float)
    dist = np.linalg.norm(cols[:, None] - cols[None], axis=-1)
    assert dist[np.triu_indices(len(cats), 1)].min() > 60


def test_deterministic_for_a_seed(ground):
    cub = boxes([("vehicle.car", 12, 0, 0.3, 1.9, 4.5, 1.6)])
    a = render(ground, cub, forward_camera(), seed=7, noise_std=3.0, exposure_jitter=0.05)
    b = render(ground, cub, forward_camera(), seed=7, noise_std=3.0, exposure_jitter=0.05)
    c = render(ground, cub, forward_camera(), seed=8, noise_std=3.0, exposure_jitter=0.05)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0]) and np.array_equal(a[1], c[1])


def test_clip_polygon_near_plane():
    square = np.array([[-1.0, 0.0, -1.0], [1.0, 0.0, -1.0], [1.0, 0.0, 3.0], [-1.0, 0.0, 3.0]])
    out = clip_polygon(square, np.array([0.0, 0.0, 1.0]), -1.0)  # keep z >= 1
    assert out.shape == (4, 3)
    assert np.allclose(sorted(out[:, 2]), [1, 1, 3, 3])
    assert clip_polygon(square, np.array([0.0, 0.0, 1.0]), -5.0).shape == (0, 3)


@pytest.mark.parametrize("shape, dtype", [((4, 1), np.int32), ((1, 4), np.int32), ((4, 1, 3), np.uint8),
                                          ((5, 7, 3), np.uint8)])
def test_masked_fill_of_any_window(shape, dtype):
    """A face's window of 4 x 1 pixels made OpenCV read the 4-tuple value as an array (make-synthetic --preset mini
    --image-size 800 450 failed in scene-0061): every window shape fills its masked pixels only."""
    from ddeval.synthetic.camera import _set_masked

    dst = np.full(shape, 9, dtype)
    mask = np.zeros(shape[:2], np.uint8)
    mask.flat[::2] = 255
    value = (3.0, 4.0, 5.0, 0.0)
    _set_masked(dst, mask, value)
    expected = np.full(shape, 9, dtype)
    expected[mask > 0] = value[:shape[2]] if len(shape) == 3 else value[0]
    assert np.array_equal(dst, expected)
