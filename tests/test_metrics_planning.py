"""Known-answer, invariant and cross-implementation tests of ddeval.metrics.planning."""
import json
import math

import numpy as np
import pytest
import shapely
import torch

from ddeval.errors import InputError
from ddeval.metrics.diversity import min_over_k_l2, mode_diversity
from ddeval.metrics.planning import PROTOCOLS, box_corners_bev, evaluate_planning, sparsedrive_yaw
from ddeval.metrics.protocols import select_obstacles
from ddeval.metrics.raster import fill_quads

T = 6


def straight(n=1, speed=4.0):
    """(n, 6, 2) straight-ahead trajectories (+y) at ``speed`` m/s."""
    y = speed * 0.5 * np.arange(1, T + 1)
    return np.stack([np.zeros(T), y], -1)[None].repeat(n, 0).astype(np.float64)


def box(x, y, l=1.0, w=1.0, yaw=0.0):
    return np.array([[x, y, 0.0, l, w, 1.5, yaw]])


def empty_boxes(n=1):
    return [[np.zeros((0, 7)) for _ in range(T)] for _ in range(n)]


def with_box(step, b, n=1):
    fb = empty_boxes(n)
    fb[0][step] = b
    return fb


# ------------------------------------------------------------------ sparsedrive (box polygon)
def test_box_on_path_collides_only_at_its_step():
    gt = straight(speed=8.0)
    pred = gt.copy()
    pred[0, :, 0] += 3.0  # prediction 3 m to the right; GT clear of the box
    fb = with_box(3, box(3.0, gt[0, 3, 1]))
    r = evaluate_planning(pred, gt, np.ones((1, T)), fb, protocol="sparsedrive")
    assert r.per_step["obj_box_col"].tolist() == [0, 0, 0, 1, 0, 0]
    assert r.per_step["obj_col"].tolist() == [0] * 6  # obj_col = GT's own collision rate


def test_box_just_outside_footprint_does_not_collide_and_touching_does():
    gt = straight(speed=8.0)
    # ego at x=0, half width 0.925; unit box centred at x = 0.925 + 0.5 + gap
    for gap, hit in ((0.1, 0), (0.0, 1), (-0.01, 1)):
        fb = with_box(2, box(0.925 + 0.5 + gap, gt[0, 2, 1] + 0.5))
        pred = gt.copy()
        g = gt.copy()
        g[0, :, 0] -= 10  # GT elsewhere
        r = evaluate_planning(pred, g, np.ones((1, T)), fb, protocol="sparsedrive")
        assert r.per_step["obj_box_col"][2] == hit, gap


def test_forward_offset_half_metre_along_yaw():
    gt = straight(speed=8.0)
    far = gt.copy()
    far[0, :, 0] -= 10
    y2 = gt[0, 2, 1]
    front = y2 + 2.042 + 0.5  # front edge with the +0.5 m offset
    for dist, hit in ((0.05, 0), (-0.05, 1)):
        fb = with_box(2, box(0.0, front + 0.5 + dist))
        r = evaluate_planning(gt, far, np.ones((1, T)), fb, protocol="sparsedrive")
        assert r.per_step["obj_box_col"][2] == hit
    # rear edge is at y - 2.042 + 0.5: a box just behind y - 1.542 misses
    fb = with_box(2, box(0.0, y2 - 1.542 - 0.5 - 0.05))
    assert evaluate_planning(gt, far, np.ones((1, T)), fb, protocol="sparsedrive").per_step["obj_box_col"][2] == 0


def test_sparsedrive_yaw_edge_cases():
    t = torch.tensor
    # stationary: ||q6 - q1|| < 0.5 -> pi/2 everywhere (0.49 vs 0.51)
    q = torch.zeros(2, T, 2, dtype=torch.float64)
    q[0, :, 0] = torch.linspace(1.0, 1.49, T)
    q[1, :, 0] = torch.linspace(1.0, 1.51, T)
    yaw = sparsedrive_yaw(q)
    assert torch.allclose(yaw[0], t(math.pi / 2, dtype=torch.float64).expand(T))
    assert abs(float(yaw[1, 0]) - math.atan2(0, 1.0 + 0.098)) < 1e-9  # origin-anchored central difference
    # stop-and-wait repeats: atan2(0, 0) = 0 (sideways); reversing points backwards
    s = torch.tensor(straight(speed=4.0))
    s[0, 4:] = s[0, 3]
    yaw = sparsedrive_yaw(s)
    assert float(yaw[0, 3]) == pytest.approx(math.pi / 2) and float(yaw[0, 4]) == 0.0 == float(yaw[0, 5])
    rev = -torch.tensor(straight(speed=4.0))
    assert float(sparsedrive_yaw(rev)[0, 2]) == pytest.approx(-math.pi / 2)


def test_gt_collision_excluded_but_counted_in_denominator():
    gt = straight(2, speed=8.0)
    fb = empty_boxes(2)
    fb[0][1] = box(0.0, gt[0, 1, 1])  # on both GT and prediction of sample 0
    r = evaluate_planning(gt, gt, np.ones((2, T)), fb, protocol="sparsedrive")
    assert r.per_step["obj_box_col"][1] == 0.0
    assert r.per_step["obj_col"][1] == 0.5  # GT rate over the 2 samples


def test_incomplete_mask_skipped_and_reported():
    gt = straight(3)
    mask = np.ones((3, T))
    mask[1, 5] = 0
    r = evaluate_planning(gt + 1.0, gt, mask, empty_boxes(3), protocol="sparsedrive", tokens=["a", "b", "c"])
    assert r.num_samples == 2 and r.num_skipped == 1
    row = r.per_sample.set_index("token").loc["b"]
    assert not row["evaluated"] and row["skip_reason"] == "incomplete_gt_mask"
    ru = evaluate_planning(gt + 1.0, gt, mask, empty_boxes(3), protocol="uniad")
    assert ru.num_samples == 3  # UniAD keeps all samples, masked steps count 0
    assert ru.per_step["L2"][5] == pytest.approx(2 * math.sqrt(2) / 3, rel=1e-6)


def test_at_t_vs_avg_up_to_t_hand_case():
    gt = straight()
    pred = gt.copy()
    pred[0, :, 0] += np.arange(1, T + 1)  # error t metres at step t
    r = evaluate_planning(pred, gt, np.ones((1, T)), empty_boxes(), protocol="sparsedrive")
    assert r.table("at_t")["L2"] == pytest.approx([2, 4, 6, 4])
    assert r.table("avg_up_to_t")["L2"] == pytest.approx([1.5, 2.5, 3.5, 2.5])
    assert r.table()["L2"] == pytest.approx([1.5, 2.5, 3.5, 2.5])  # SparseDrive publishes avg-up-to-t
    ru = evaluate_planning(pred, gt, np.ones((1, T)), empty_boxes(), protocol="uniad")
    assert ru.table()["L2"] == pytest.approx([2, 4, 6, 4])  # UniAD publishes at t


# ------------------------------------------------------------------ grid protocols
def grid(n=1, size=200):
    return np.zeros((n, T, size, size), dtype=bool)


def test_stp3_point_and_box_checks_and_clamping():
    gt = straight(speed=8.0)
    far = gt.copy()
    far[0, :, 0] += 30
    occ = grid()
    # cell under the predicted point at step 0 (row = trunc((y + 49.75)/0.5), col = trunc((-x + 49.75)/0.5))
    y0 = gt[0, 0, 1]
    occ[0, 0, int((y0 + 49.75) / 0.5), int(49.75 / 0.5)] = True
    r = evaluate_planning(gt, far, np.ones((1, T)), None, protocol="stp3", occupancy=occ)
    assert r.per_step["obj_col"][0] == 1 and r.per_step["obj_box_col"][0] == 1
    # clamping: a prediction 80 m ahead is tested against the border row
    pred = straight(speed=8.0)
    pred[0, 5, 1] = 80.0
    occ = grid()
    occ[0, 5, 199, 99] = True
    r = evaluate_planning(pred, far, np.ones((1, T)), None, protocol="stp3", occupancy=occ)
    assert r.per_step["obj_box_col"][5] == 1 and r.per_step["obj_col"][5] == 0  # point is off-grid


def test_vad_point_check_bug_reads_shifted_cell():
    gt = straight(speed=8.0)
    far = gt.copy()
    far[0, :, 0] += 30
    occ = grid()
    occ[0, 0, int((24.875 - gt[0, 0, 1]) / 0.5), int(24.875 / 0.5)] = True  # ~25 m away from the ego
    r = evaluate_planning(gt, far, np.ones((1, T)), None, protocol="vad", occupancy=occ)
    assert r.table()["obj_col"][0] == pytest.approx(0.5)  # mean over the first 2 steps
    assert r.per_step["obj_box_col"][0] == 0


def test_bevplanner_any_within_horizon_and_rotated_footprint():
    gt = straight(speed=8.0)
    far = gt.copy()
    far[0, :, 0] += 30
    fb = with_box(4, box(0.0, gt[0, 4, 1]))
    r = evaluate_planning(gt, far, np.ones((1, T)), fb, protocol="bevplanner")
    assert r.table()["obj_box_col"][:3] == [0.0, 0.0, 1.0]  # max over first 2k steps
    assert r.table("avg_up_to_t")["obj_box_col"][2] == pytest.approx(1 / 6)


def test_rasterised_box_collides_on_every_grid_protocol():
    gt = straight(speed=8.0)
    far = gt.copy()
    far[0, :, 0] += 30
    fb = with_box(2, box(0.0, gt[0, 2, 1] + 1.0, l=2.0, w=2.0))
    for name in ("stp3", "vad", "uniad", "bevplanner"):
        r = evaluate_planning(gt, far, np.ones((1, T)), fb, protocol=name)
        assert r.per_step["obj_box_col"].tolist() == [0, 0, 1, 0, 0, 0], name


def test_road_boundary_intersection():
    gt = straight(speed=8.0)
    pred = gt.copy()
    pred[0, :, 0] += 3.0
    bnd = [[np.array([[3.0, -10.0], [3.0, 40.0]])]]  # a boundary line at x = 3 m
    r = evaluate_planning(pred, gt, np.ones((1, T)), empty_boxes(), protocol="bevplanner", boundaries=bnd)
    assert r.table()["obj_box_col_plus"][:3] == [1.0, 1.0, 1.0]
    assert r.table()["obj_box_col"][:3] == [0.0, 0.0, 0.0]


# ------------------------------------------------------------------ invariants and API
@pytest.mark.parametrize("name", sorted(PROTOCOLS))
def test_gt_as_prediction_and_translation_invariants(name):
    rng = np.random.default_rng(0)
    gt = np.cumsum(rng.normal([0, 2], [0.3, 1], (8, T, 2)), 1)
    fb = [[np.concatenate([rng.uniform(-20, 20, (5, 2)), np.zeros((5, 1)), rng.uniform(1, 4, (5, 3)),
                           rng.uniform(-3, 3, (5, 1))], 1) for _ in range(T)] for _ in range(8)]
    mask = np.ones((8, T))
    args = (gt.copy(), mask.copy(), [[b.copy() for b in s] for s in fb])
    r = evaluate_planning(gt, *args, protocol=name)
    assert np.all(r.per_step["L2"] == 0) and np.all(r.per_step["obj_box_col"] == 0)
    moved = gt + np.array([0.3, 0.4])
    r = evaluate_planning(moved, gt, mask, fb, protocol=name)
    assert r.per_step["L2"] == pytest.approx(np.full(T, 0.5), abs=1e-6)
    assert np.array_equal(args[0], gt) and all(np.array_equal(a, b) for s, s2 in zip(args[2], fb)
                                                for a, b in zip(s, s2))


def test_inputs_not_modified_torch_and_shape_errors():
    pred = torch.tensor(straight(2) + 1.0, dtype=torch.float32)
    gt = torch.tensor(straight(2), dtype=torch.float32)
    p0, g0 = pred.clone(), gt.clone()
    evaluate_planning(pred, gt, torch.ones(2, T), empty_boxes(2), protocol="sparsedrive")
    evaluate_planning(pred, gt, torch.ones(2, T), empty_boxes(2), protocol="uniad")
    assert torch.equal(pred, p0) and torch.equal(gt, g0)
    with pytest.raises(InputError, match=r"expected \(N, 6, 2\), found \(2, 5, 2\)"):
        evaluate_planning(pred[:, :5], gt[:, :5], torch.ones(2, 5), empty_boxes(2))
    with pytest.raises(InputError, match="planning protocol: expected one of"):
        evaluate_planning(pred, gt, torch.ones(2, T), empty_boxes(2), protocol="nope")


def test_zero_samples_gives_nan_result():
    r = evaluate_planning(np.zeros((0, T, 2)), np.zeros((0, T, 2)), np.zeros((0, T)), [], protocol="sparsedrive")
    assert r.num_samples == 0 and np.isnan(r.table()["L2"]).all()


def test_breakdown_and_to_dict_json():
    import json
    gt = straight(3)
    gt[2] = 0.0  # stationary
    r = evaluate_planning(gt + 0.1, gt, np.ones((3, T)), empty_boxes(3), protocol="sparsedrive",
                          commands=np.eye(3)[[0, 2, 2]])
    assert r.breakdown["command=straight"]["num_samples"] == 2
    assert r.breakdown["motion=stationary"]["num_samples"] == 1
    d = json.loads(json.dumps(r.to_dict()))
    assert d["protocol"]["name"] == "sparsedrive" and d["protocol"]["reference"]


# ------------------------------------------------------------------ independent loop implementation
def _loop_sparsedrive(pred, gt, boxes):
    """Straightforward per-sample / per-box reference written independently (float64)."""
    n = len(pred)
    col = np.zeros((n, T))
    gcol = np.zeros((n, T))
    for i in range(n):
        for traj, out in ((gt[i], gcol), (pred[i], col)):
            yaw = sparsedrive_yaw(torch.tensor(traj[None]))[0].numpy()
            for t in range(T):
                cx = traj[t, 0] + 0.5 * math.cos(yaw[t])
                cy = traj[t, 1] + 0.5 * math.sin(yaw[t])
                ego = box_corners_bev(np.array([[cx, cy, 0, 4.084, 1.85, 1.56, yaw[t]]]))[0]
                ego_p = shapely.Polygon(ego)
                for b in boxes[i][t]:
                    if ego_p.intersects(shapely.Polygon(box_corners_bev(b[None])[0])):
                        out[i, t] = 1
                        break
    return (col * (1 - gcol)).mean(0), gcol.mean(0)


def test_sparsedrive_agrees_with_loop_on_random_inputs():
    rng = np.random.default_rng(3)
    n = 30
    gt = np.cumsum(rng.normal([0, 2.5], [0.4, 1.5], (n, T, 2)), 1)
    pred = gt + rng.normal(0, 1.0, gt.shape)
    fb = [[np.concatenate([gt[i, t] + rng.normal(0, 4, (6, 2)), np.zeros((6, 1)), rng.uniform(0.5, 5, (6, 3)),
                           rng.uniform(-3, 3, (6, 1))], 1) for t in range(T)] for i in range(n)]
    r = evaluate_planning(pred, gt, np.ones((n, T)), fb, protocol="sparsedrive")
    box_col, gt_col = _loop_sparsedrive(pred, gt, fb)
    assert r.per_step["obj_box_col"] == pytest.approx(box_col)
    assert r.per_step["obj_col"] == pytest.approx(gt_col)
    assert gt_col.sum() > 0 and box_col.sum() > 0


def _loop_grid_stp3(pred, gt, occ):
    """Loop implementation of the ST-P3 footprint test (row = forward, col = left)."""
    cells = [(r, c) for r in range(97, 105) for c in range(98, 102)]

    def hit(traj, i, t):
        return any(occ[i, t, min(max(int(traj[t, 1] / 0.5 + r), 0), 199),
                       min(max(int(-traj[t, 0] / 0.5 + c), 0), 199)] for r, c in cells)
    out = np.zeros(T)
    for i in range(len(pred)):
        for t in range(T):
            out[t] += hit(pred[i], i, t) and not hit(gt[i], i, t)
    return out / len(pred)


def test_stp3_agrees_with_loop_on_random_grids():
    rng = np.random.default_rng(4)
    n = 20
    gt = np.cumsum(rng.normal([0, 3], [0.5, 1.5], (n, T, 2)), 1)
    pred = gt + rng.normal(0, 1.5, gt.shape)
    occ = rng.random((n, T, 200, 200)) < 0.05
    r = evaluate_planning(pred, gt, np.ones((n, T)), None, protocol="stp3", occupancy=occ)
    assert r.per_step["obj_box_col"] == pytest.approx(_loop_grid_stp3(pred, gt, occ), abs=1e-7)


# ------------------------------------------------------------------ rasteriser and helpers
def test_fill_quads_matches_opencv():
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(5)
    b = 400
    verts = np.concatenate([rng.integers(-15, 75, (b // 2, 4, 2)),
                            np.round(rng.uniform(0, 60, (b // 2, 1, 2)) + rng.normal(0, 6, (b // 2, 4, 2)))])
    verts = verts.astype(np.int64)
    mine = fill_quads((b, 60, 60), np.arange(b), verts)
    for i in range(b):
        ref = np.zeros((60, 60), np.uint8)
        cv2.fillPoly(ref, [verts[i].astype(np.int32)], 1)
        assert np.array_equal(ref > 0, mine[i]), verts[i].tolist()


def test_select_obstacles_rules():
    boxes = np.array([[0, 0, 0, 4, 2, 1.5, 0], [20, 0, 0, 4, 2, 1.5, 0], [0, 0, 0, 0.5, 0.5, 1, 0],
                      [1, 1, 0, 0.5, 0.5, 1.7, 0]], dtype=float)
    names = ["vehicle.car", "car", "movable_object.trafficcone", "human.pedestrian.adult"]
    assert select_obstacles("sparsedrive", boxes, names).tolist() == [True] * 4
    assert select_obstacles("stp3", boxes, names).tolist() == [True, True, False, True]
    assert select_obstacles("uniad", boxes, names).tolist() == [True, True, False, False]
    assert select_obstacles("vad", boxes, names).tolist() == [True, False, False, True]


# each box: (name, lidar points, radar points); near the origin, so VAD's range filter keeps all of them
_OBSTACLE_CASES = [
    ("car", 5, 0), ("car", 0, 3), ("car", 0, 0),  # lidar-seen, radar-only, no points at all
    ("vehicle.emergency.ambulance", 4, 1), ("human.pedestrian.wheelchair", 2, 0), ("pedestrian", 0, 2),
    ("barrier", 9, 0), ("traffic_cone", 0, 0), ("bus", 3, 3),
]
# which of them each reference counts (its file:line in docs/conventions.md, "Obstacle selection")
_OBSTACLE_WANT = {
    "sparsedrive": [1, 0, 0, 1, 1, 0, 1, 0, 1],  # any class, num_lidar_pts > 0
    "stp3": [1, 1, 1, 1, 1, 1, 0, 0, 1],         # category contains vehicle / human, no point filter
    "vad": [1, 0, 0, 0, 0, 0, 0, 0, 1],          # detection class vehicle / pedestrian, num_lidar_pts > 0
    "uniad": [1, 1, 1, 0, 0, 0, 0, 0, 1],        # 7 vehicle classes, no point filter
    "bevplanner": [1, 1, 0, 0, 0, 0, 0, 0, 1],   # 7 vehicle classes, lidar + radar > 0
}


@pytest.mark.parametrize("protocol", sorted(_OBSTACLE_WANT))
def test_select_obstacles_points_and_classes(protocol):
    """Radar-only boxes count under bevplanner, not sparsedrive / vad; point-less boxes only under the references
    without a point filter (stp3, uniad); emergency vehicles and wheelchairs only where the category test is a
    substring test (stp3) or there is no class filter (sparsedrive)."""
    names = [c[0] for c in _OBSTACLE_CASES]
    lidar = np.array([c[1] for c in _OBSTACLE_CASES])
    radar = np.array([c[2] for c in _OBSTACLE_CASES])
    boxes = np.zeros((len(names), 7)) + [1.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.0]
    got = select_obstacles(protocol, boxes, names, lidar, radar)
    assert got.astype(int).tolist() == _OBSTACLE_WANT[protocol]


def test_stp3_future_obstacles_need_an_instance_seen_in_the_past_frames():
    from ddeval.metrics.protocols import seen_instances

    # past / present annotations: instance 1 car visible, 2 car 0-40 % visible only, 3 pedestrian, 4 barrier
    seen = seen_instances("stp3", ["car", "car", "car", "pedestrian", "barrier"], np.array([1, 2, 1, 3, 4]),
                          np.array([4, 1, 1, 2, 4]))
    assert seen.tolist() == [1, 3]
    boxes = np.zeros((4, 7)) + [1.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.0]
    names = ["car", "car", "pedestrian", "car"]
    ids = np.array([1, 2, 3, 9])  # 9: appears only in the future
    assert select_obstacles("stp3", boxes, names, instances=ids, seen=seen).tolist() == [True, False, True, False]
    assert select_obstacles("stp3", boxes, names).tolist() == [True] * 4  # seen=None: the caller applied the rule
    # other cards have no history rule
    assert select_obstacles("uniad", boxes, names, instances=ids, seen=seen).tolist() == [True, True, False, True]


def test_select_obstacles_bad_inputs():
    boxes = np.zeros((2, 7))
    with pytest.raises(InputError, match="2 names"):
        select_obstacles("uniad", boxes, ["car"])
    with pytest.raises(InputError, match="2 values"):
        select_obstacles("sparsedrive", boxes, ["car", "car"], num_lidar_pts=[1])
    with pytest.raises(InputError, match="num_lidar_pts and num_radar_pts"):
        select_obstacles("bevplanner", boxes, ["car", "car"], num_lidar_pts=[1, 0])
    with pytest.raises(InputError, match="seen without instances"):
        select_obstacles("stp3", boxes, ["car", "car"], seen=[1])


def test_min_over_k_and_diversity():
    gt = straight(1)
    cands = np.stack([gt[0] + 2.0, gt[0] + 0.1, gt[0] - 1.0])[None]
    out = min_over_k_l2(cands, gt)
    assert out["best_mode"][0] == 1 and out["minADE"][0] == pytest.approx(0.1 * math.sqrt(2))
    same = np.repeat(gt[:, None], 4, axis=1)
    assert mode_diversity(same)[0] == pytest.approx(0.0, abs=1e-12)
    apart = np.stack([gt[0], gt[0] + [20.0, 0.0]])[None]
    assert 0.45 < mode_diversity(apart)[0] < 0.5  # two disjoint-but-for-the-origin modes -> just under 1/2


# ------------------------------------------------------------------ label code and frames (hand-built cases)
def test_label_vertex_rules_pinned_per_protocol():
    """One box, cells computed by hand from each reference's label code (see docs/conventions.md)."""
    from ddeval.metrics.planning import rasterise_obstacles

    b = [[box(3.2, 10.1, l=2.0, w=1.0, yaw=math.pi / 2)] + [np.zeros((0, 7))] * (T - 1)]  # x in [2.7, 3.7]
    # ST-P3: row = round((y + 50)/0.5) over y in [9.1, 11.1]; col = round((-x + 50)/0.5) over -x in [-3.7, -2.7]
    occ = rasterise_obstacles(b, "stp3")[0, 0]
    rows, cols = np.nonzero(occ)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (118, 122, 93, 95)
    # UniAD: row = round((y + 50)/0.5), col = round((x + 50)/0.5)
    rows, cols = np.nonzero(rasterise_obstacles(b, "uniad")[0, 0])
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (118, 122, 105, 107)
    # VAD cv frame: row = round((50 - y)/0.5), col = round((x + 50)/0.5)
    rows, cols = np.nonzero(rasterise_obstacles(b, "vad")[0, 0])
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (78, 82, 105, 107)


def test_bevplanner_boxes_are_drawn_on_the_rear_axle_grid():
    """BEV-Planner's boxes are in the ego (rear-axle) frame: lidar y maps to x_e = y + 0.985793 m."""
    from ddeval.metrics.planning import rasterise_boundaries, rasterise_obstacles

    card = PROTOCOLS["bevplanner"]
    assert card.version == "1.3" and card.obstacle_forward_shift == 0.985793
    b = [[box(0.0, 10.0, l=2.0, w=1.0, yaw=math.pi / 2)] + [np.zeros((0, 7))] * (T - 1)]
    rows, cols = np.nonzero(rasterise_obstacles(b, "bevplanner")[0, 0])
    # col = int((x_e + 49.95)/0.1) over x_e in [9.985793, 11.985793]; row = int((y_e + 49.95)/0.1), y_e in [-.5, .5]
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (494, 504, 599, 619)
    bnd = rasterise_boundaries([[np.array([[0.0, 10.0], [0.0, 12.0]])]], "bevplanner")[0]
    rows, cols = np.nonzero(bnd)
    assert set(rows.tolist()) == {499} and (cols.min(), cols.max()) == (609, 629)  # x_e in [10.99, 12.99]


@pytest.mark.parametrize("rear, hit", [(2.8, 0), (2.3, 1)])
def test_bevplanner_footprint_front_is_2542_m_ahead_of_the_lidar(rear, hit):
    """Footprint front = 3.528 m ahead of the rear axle = 2.542 m ahead of the lidar (ST-P3's lidar + 0.5 m)."""
    pred = np.zeros((1, T, 2))  # standing still: heading 0, footprint straight ahead
    far = pred.copy()
    far[0, :, 0] += 30
    fb = [[box(0.0, rear + 1.0, l=2.0, w=1.0, yaw=math.pi / 2) for _ in range(T)]]
    r = evaluate_planning(pred, far, np.ones((1, T)), fb, protocol="bevplanner")
    assert r.per_step["obj_box_col"].tolist() == [hit] * T


# ------------------------------------------------------------------ bevplanner: per-sample LIDAR_TOP calibration
NOMINAL_L2E = np.array([[0, 1, 0, 0.985793], [-1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def lidar2ego(yaw_deg, t, tilt_deg=0.0):
    """(4, 4) LIDAR_TOP -> ego: Rz(yaw) @ Rx(tilt) and translation t (nuScenes: yaw ~ -90 deg, tilt ~ 1.4 deg)."""
    a, b = math.radians(yaw_deg), math.radians(tilt_deg)
    rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rz @ rx, t
    return m


CALIB = lidar2ego(-90.5, (0.94, 0.02, 1.8))


def _cells_bev(x, y):
    """BEV-Planner's vertex rule int((v - bx) / dx) with float32 bx, dx: (col, row) from ego x, y."""
    bx, dx = float(np.float32(-49.95)), float(np.float32(0.1))
    return np.trunc((np.asarray(x) - bx) / dx).astype(int), np.trunc((np.asarray(y) - bx) / dx).astype(int)


def test_bevplanner_calibration_moves_box_cells_predictably():
    """A 2 x 1 m box 20 m ahead of the lidar: with the rotation -90.5 deg and t = (0.94, 0.02, 1.8) its ego corners
    are R p + t (box yaw + the rotation's yaw), one cell back and one or two cells to the right of the nominal."""
    from ddeval.metrics.planning import rasterise_obstacles

    b = [[box(0.0, 20.0, l=2.0, w=1.0, yaw=math.pi / 2)] + [np.zeros((0, 7))] * (T - 1)]
    corners = np.array([[-0.5, 19.0], [0.5, 19.0], [0.5, 21.0], [-0.5, 21.0]])  # lidar frame
    ego = corners @ CALIB[:2, :2].T + CALIB[:2, 3]  # independent: the full rigid map of the corners (z = 0)
    cols, rows = _cells_bev(ego[:, 0], ego[:, 1])
    r, c = np.nonzero(rasterise_obstacles(b, "bevplanner", lidar2ego=CALIB[None])[0, 0])
    assert (r.min(), r.max(), c.min(), c.max()) == (rows.min(), rows.max(), cols.min(), cols.max()) == (
        492, 503, 698, 718)
    r, c = np.nonzero(rasterise_obstacles(b, "bevplanner")[0, 0])  # nominal: x_e = y + 0.985793, y_e = -x
    assert (r.min(), r.max(), c.min(), c.max()) == (494, 504, 699, 719)


def test_bevplanner_calibration_moves_boundary_cells_predictably():
    """Lidar-frame boundary (0, 10) -> (0, 12): ego Rot(-90.5 deg) p + (0.94, 0.02) is row 498, cols 608..628 (the
    nominal map gives row 499, cols 609..629)."""
    from ddeval.metrics.planning import rasterise_boundaries

    line = [[np.array([[0.0, 10.0], [0.0, 12.0]])]]
    ego = line[0][0] @ CALIB[:2, :2].T + CALIB[:2, 3]
    cols, rows = _cells_bev(ego[:, 0], ego[:, 1])
    r, c = np.nonzero(rasterise_boundaries(line, "bevplanner", CALIB[None])[0])
    assert set(r.tolist()) == set(rows.tolist()) == {498} and (c.min(), c.max()) == tuple(cols) == (608, 628)
    r, c = np.nonzero(rasterise_boundaries(line, "bevplanner")[0])
    assert set(r.tolist()) == {499} and (c.min(), c.max()) == (609, 629)


def test_bevplanner_calibration_changes_a_collision():
    """Standing still, the footprint's front column is 534 (x_e < 3.528 m). A box whose rear edge is 2.59 m ahead of
    the lidar sits at x_e = 3.576 m (column 535: clear) with the nominal 0.985793 m, but at x_e = 3.526 m (column
    534: collision) with the sample's own lidar position 0.94 m ahead of the rear axle."""
    pred = np.zeros((1, T, 2))
    far = pred.copy()
    far[0, :, 0] += 30
    fb = [[box(0.0, 3.59, l=2.0, w=1.0, yaw=math.pi / 2) for _ in range(T)]]
    nominal = evaluate_planning(pred, far, np.ones((1, T)), fb, protocol="bevplanner")
    own = evaluate_planning(pred, far, np.ones((1, T)), fb, protocol="bevplanner", lidar2ego=CALIB[None])
    assert nominal.per_step["obj_box_col"].tolist() == [0] * T
    assert own.per_step["obj_box_col"].tolist() == [1] * T


def test_bevplanner_none_and_nominal_matrix_reproduce_card_1_1():
    """lidar2ego=None is the nominal calibration: identical results; the exact nominal matrix gives them too."""
    rng = np.random.default_rng(3)
    n = 30
    gt = np.cumsum(rng.normal([0, 2], [0.3, 1], (n, T, 2)), 1).astype(np.float32)
    pred = (gt + rng.normal(0, 0.8, gt.shape)).astype(np.float32)
    fb = [[np.concatenate([rng.uniform(-15, 15, (8, 1)), rng.uniform(-5, 30, (8, 1)), np.zeros((8, 1)),
                           rng.uniform(1, 5, (8, 3)), rng.uniform(-3, 3, (8, 1))], 1) for _ in range(T)]
          for _ in range(n)]
    bnd = [[rng.uniform(-20, 20, (5, 2)) for _ in range(3)] for _ in range(n)]
    args = (pred, gt, np.ones((n, T)), fb)
    base = evaluate_planning(*args, protocol="bevplanner", boundaries=bnd)
    for l2e in (None, np.repeat(NOMINAL_L2E[None], n, 0)):
        r = evaluate_planning(*args, protocol="bevplanner", boundaries=bnd, lidar2ego=l2e)
        assert json.dumps(r.to_dict()) == json.dumps(base.to_dict())  # (NaN-safe: empty breakdown groups)
        assert r.per_sample.equals(base.per_sample)
    assert base.per_step["obj_box_col"].sum() > 0 and base.per_step["obj_box_col_plus"].sum() > 0
    # the other protocols ignore it
    own = np.repeat(CALIB[None], n, 0)
    for name in ("sparsedrive", "stp3", "vad", "uniad"):
        assert json.dumps(evaluate_planning(*args, protocol=name, lidar2ego=own).to_dict()) == json.dumps(
            evaluate_planning(*args, protocol=name).to_dict())


def test_bevplanner_waypoints_and_headings_are_exact_with_a_tilted_lidar():
    """A tilted LIDAR_TOP (1.4 deg) sees a horizontal ego displacement d as (R^T d)_xy; the protocol recovers d_xy
    exactly with (R[:2, :2]^T)^-1, where R[:2, :2] itself would be ~1 cm off at 30 m. Box headings alike."""
    from ddeval.metrics.planning import _boxes_to_ego, _lidar_to_grid_xy

    m = lidar2ego(-90.3, (0.985793, 0.0, 1.84), tilt_deg=1.4)
    d = np.stack([np.linspace(5, 30, T), np.linspace(0.5, 12, T), np.zeros(T)], -1)  # ego frame, horizontal
    lidar = (d @ m[:3, :3])[:, :2]  # (R^T d)_xy
    got = _lidar_to_grid_xy(torch.from_numpy(lidar[None]), PROTOCOLS["bevplanner"], m[None])[0].numpy()
    np.testing.assert_allclose(got, d[:, :2], atol=1e-12)
    assert np.abs(lidar @ m[:2, :2].T - d[:, :2]).max() > 5e-3
    theta = 0.7  # ego-frame heading of an upright box
    h = np.array([math.cos(theta), math.sin(theta), 0.0]) @ m[:3, :3]
    centre = np.array([3.0, 12.0, -1.5])
    b = np.array([[*centre, 4.0, 2.0, 1.5, math.atan2(h[1], h[0])]])
    e = _boxes_to_ego(b, m[None])
    np.testing.assert_allclose(e[0, :3], m[:3, :3] @ centre + m[:3, 3], atol=1e-12)
    assert e[0, 6] == pytest.approx(theta, abs=1e-12)
    # the GT as prediction has L2 0 in the ego axes too
    gt = lidar[None].repeat(2, 0)
    r = evaluate_planning(gt, gt, np.ones((2, T)), empty_boxes(2), protocol="bevplanner",
                          lidar2ego=np.repeat(m[None], 2, 0))
    assert r.table()["L2"] == [0.0, 0.0, 0.0, 0.0]


def test_bevplanner_ego_frame_boundaries_use_float32_cells():
    """boundaries_frame="ego": points drawn as given, with the reference's float32 arithmetic; x = 17.849998 m
    (a float32) is column 678 in float32 but 677 in float64."""
    from ddeval.metrics.planning import rasterise_boundaries

    x = np.float32(17.849998474121094)
    line = [[np.array([[x, 0.0], [x, 0.35]], dtype=np.float32)]]
    r, c = np.nonzero(rasterise_boundaries(line, "bevplanner", boundaries_frame="ego")[0])
    assert set(c.tolist()) == {678} and (r.min(), r.max()) == (499, 503)
    assert int((float(x) + float(np.float32(49.95))) / float(np.float32(0.1))) == 677


def test_bevplanner_bad_lidar2ego_and_frame_are_one_clear_error():
    from ddeval.errors import InputError

    gt = straight(2)
    args = (gt, gt, np.ones((2, T)), empty_boxes(2))
    with pytest.raises(InputError, match=r"lidar2ego: expected \(2, 4, 4\)"):
        evaluate_planning(*args, protocol="bevplanner", lidar2ego=np.eye(4)[None])
    skew = np.repeat(np.eye(4)[None], 2, 0)
    skew[:, 0, 1] = 0.1
    with pytest.raises(InputError, match="rigid transforms"):
        evaluate_planning(*args, protocol="bevplanner", lidar2ego=skew)
    nan = np.repeat(np.eye(4)[None], 2, 0)
    nan[1, 0, 3] = np.nan
    with pytest.raises(InputError, match="finite"):
        evaluate_planning(*args, protocol="bevplanner", lidar2ego=nan)
    with pytest.raises(InputError, match="boundaries_frame"):
        evaluate_planning(*args, protocol="bevplanner", boundaries_frame="global")


def test_multi_mode_metrics_refuse_wrong_shapes_with_one_error_type():
    with pytest.raises(InputError, match=r"mode_diversity candidates: expected shape \(N, K, T, 2\), found shape"):
        mode_diversity(np.zeros((2, 6, 2)))
    with pytest.raises(InputError, match=r"min_over_k_l2 candidates / gt: expected shapes"):
        min_over_k_l2(np.zeros((2, 3, 6, 2)), np.zeros((2, 5, 2)))


def test_expand_ranges_hand_case_and_against_a_loop():
    from ddeval.ranges import expand_ranges

    owner, index = expand_ranges(np.array([5, 0, 9]), np.array([2, 3, 0]))
    assert owner.tolist() == [0, 0, 1, 1, 1] and index.tolist() == [5, 6, 0, 1, 2]
    rng = np.random.default_rng(0)
    starts, counts = rng.integers(0, 50, 40), rng.integers(0, 5, 40)
    owner, index = expand_ranges(starts, counts)
    loop = [(i, s + k) for i, (s, c) in enumerate(zip(starts, counts)) for k in range(c)]
    assert list(zip(owner.tolist(), index.tolist())) == loop
    assert [len(a) for a in expand_ranges(np.zeros(0), np.zeros(0))] == [0, 0]
