"""The windowed, chunked grid route equals the whole-grid route cell for cell and flag for flag."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ddeval.metrics.planning import PROTOCOLS, evaluate_planning
from ddeval.metrics.planning_geometry import footprint_indices, lidar_to_grid_xy, point_indices
from ddeval.metrics.planning_grid import (boundary_segments, flags_from_grids, rasterise_boundaries,
                                          rasterise_obstacles, window_flags)
from ddeval.metrics.raster import cells_covered, draw_lines, fill_quads

T = 6
GRID = ("stp3", "vad", "uniad", "bevplanner")


def _quads(rng, b: int, extent: float) -> np.ndarray:
    """(b, 4, 2) integer rotated rectangles, many crossing the image border or off it."""
    ctr = rng.uniform(-15, extent + 15, (b, 1, 2))
    half = rng.uniform(0, 20, (b, 1, 2)) * np.array([[-1, -1], [-1, 1], [1, 1], [1, -1]])[None]
    a = rng.uniform(0, 2 * np.pi, b)[:, None]
    rot = np.stack([np.cos(a) * half[..., 0] - np.sin(a) * half[..., 1],
                    np.sin(a) * half[..., 0] + np.cos(a) * half[..., 1]], -1)
    return np.round(rot + ctr).astype(np.int64)


@pytest.mark.parametrize("seed", range(4))
def test_cells_covered_equals_full_images_everywhere(seed):
    """Every cell of every image, asked as 1-cell and as K-cell windows, for quads (fillPoly) and lines."""
    rng = np.random.default_rng(seed)
    n, h, w = 4, int(rng.integers(15, 60)), int(rng.integers(15, 60))
    quads, img = _quads(rng, 50, max(h, w)), rng.integers(0, n, 50)
    segs = rng.integers(-25, max(h, w) + 25, (50, 2, 2))
    full, lines = fill_quads((n, h, w), img, quads), draw_lines((n, h, w), img, segs[:, 0], segs[:, 1])
    rr, cc = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    qk = np.repeat(np.arange(n), h * w)
    qr, qc = np.tile(rr.ravel(), n)[:, None], np.tile(cc.ravel(), n)[:, None]
    assert (cells_covered((h, w), quads, img, qk, qr, qc)[:, 0] == full.reshape(-1)).all()
    assert (cells_covered((h, w), segs, img, qk, qr, qc, fill=False)[:, 0] == lines.reshape(-1)).all()
    q = 80  # windows of scattered cells, clipped onto the border like clipped footprints
    qk = rng.integers(0, n, q)
    qr = np.clip(rng.integers(-5, h + 5, (q, 1)) + rng.integers(0, 9, (q, 20)), 0, h - 1)
    qc = np.clip(rng.integers(-5, w + 5, (q, 1)) + rng.integers(0, 6, (q, 20)), 0, w - 1)
    assert (cells_covered((h, w), quads, img, qk, qr, qc) == full[qk[:, None], qr, qc]).all()
    assert (cells_covered((h, w), segs, img, qk, qr, qc, fill=False) == lines[qk[:, None], qr, qc]).all()
    assert full.any() and lines.any()


def _case(rng, n: int):
    """Trajectories that leave the grid, boxes at the grid edge and beyond, masked steps, boundaries."""
    gt = np.cumsum(np.stack([rng.normal(0, 1.0, (n, T)), rng.uniform(-2, 12, (n, T))], -1), 1).astype(np.float32)
    pred = (gt + rng.normal(0, 1.5, gt.shape)).astype(np.float32)
    pred[: n // 4] *= 6  # footprints partly or wholly outside the grid (clamped onto the border)
    mask = np.ones((n, T), np.float32)
    mask[rng.random(n) < 0.3, rng.integers(1, T):] = 0
    boxes = []
    for i in range(n):
        per = []
        for t in range(T):
            k = int(rng.integers(0, 12))
            edge = rng.choice([-49.9, 49.9, -50.6, 50.4], (k, 1))
            centre = np.where(rng.random((k, 1)) < 0.3, np.concatenate([edge, rng.uniform(-55, 55, (k, 1))], 1),
                              pred[i, t] + rng.normal(0, 2.5, (k, 2)))
            per.append(np.concatenate([centre, np.zeros((k, 1)), rng.uniform(0.2, 9, (k, 1)),
                                       rng.uniform(0.2, 3, (k, 1)), np.full((k, 1), 1.5),
                                       rng.uniform(-np.pi, np.pi, (k, 1))], 1).astype(np.float32))
        boxes.append(per)
    bnd = [[pred[i] + rng.normal(0, 2, (T, 2)).astype(np.float32), rng.uniform(-52, 52, (5, 2))]
           for i in range(n)]
    ang = rng.normal(-np.pi / 2, 0.02, n)
    l2e = np.tile(np.eye(4), (n, 1, 1))
    l2e[:, 0, 0], l2e[:, 0, 1], l2e[:, 1, 0], l2e[:, 1, 1] = np.cos(ang), -np.sin(ang), np.sin(ang), np.cos(ang)
    l2e[:, 0, 3] = 0.985793
    return pred, gt, mask, boxes, bnd, l2e


@pytest.mark.parametrize("name", GRID)
@pytest.mark.parametrize("seed", range(2))
def test_window_flags_equal_full_grid_flags(name, seed):
    """Flags from windows (small chunks, so chunk borders are crossed) = flags from whole rasters; and the cells
    under every footprint equal the whole raster's cells there."""
    card = PROTOCOLS[name]
    rng = np.random.default_rng(10 + seed)
    n = 9 if card.grid_size > 500 else 24
    pred, gt, mask, boxes, bnd, l2e = _case(rng, n)
    for calibration in ((None, l2e) if card.ego_frame else (None,)):
        p, g = (lidar_to_grid_xy(torch.from_numpy(x), card, calibration) for x in (pred, gt))
        occ = rasterise_obstacles(boxes, card, mask, calibration)
        lines = rasterise_boundaries(bnd, card, calibration) if card.ego_frame else None
        want = flags_from_grids(p, g, occ, lines, card)
        flat = [(b, i, t) for i, per in enumerate(boxes) for t, b in enumerate(per)]
        got = window_flags(p, g, np.concatenate([b for b, _, _ in flat]),
                           np.concatenate([np.full(len(b), i) for b, i, _ in flat]),
                           np.concatenate([np.full(len(b), t) for b, _, t in flat]), card, mask, calibration,
                           boundary_segments(bnd, card, calibration, "lidar") if card.ego_frame else None, chunk=4)
        assert sorted(got) == sorted(want)
        for key in want:
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)
        assert want["col"].any() and (~want["col"]).any()
        if card.masked_step_occupancy == "ignore_frame":
            assert got["col"][mask == 0].all()
        r, c = footprint_indices(p, card)
        ni, ti = np.arange(n)[:, None, None], np.arange(T)[None, :, None]
        border = (r == 0) | (r == card.grid_size - 1) | (c == 0) | (c == card.grid_size - 1)
        assert border.any()  # footprints clamped onto the border are in the case
        pr, pc = point_indices(p, card)
        assert ((pr < 0) | (pr >= card.grid_size) | (pc < 0) | (pc >= card.grid_size)).any()
        assert occ[ni, ti, r, c].any()


@pytest.mark.parametrize("name", GRID)
def test_evaluate_planning_windowed_equals_given_full_occupancy(name):
    """The public route (windows) and the occupancy= route (whole grids the caller built) give the same result."""
    card = PROTOCOLS[name]
    rng = np.random.default_rng(3)
    pred, gt, mask, boxes, bnd, _ = _case(rng, 8)
    occ = rasterise_obstacles(boxes, card, mask)
    extra = {"boundaries": bnd} if card.ego_frame else {}
    a = evaluate_planning(pred, gt, mask, boxes, protocol=name, **extra)
    b = evaluate_planning(pred, gt, mask, None, protocol=name, occupancy=occ, **extra)
    assert json.dumps(a.to_dict()) == json.dumps(b.to_dict())
    assert a.per_sample.equals(b.per_sample)


def test_quad_overlap_verdicts_agree_with_shapely_including_touching():
    """The separating-axis shortcut of the box-polygon test decides only clear cases, and those as shapely does;
    exact touching (shared edges / corners) is left to shapely."""
    import shapely

    from ddeval.metrics.planning_geometry import box_corners_bev, quad_overlap

    rng = np.random.default_rng(5)
    n = 4000
    a = np.concatenate([rng.uniform(-3, 3, (n, 2)), np.zeros((n, 1)), rng.uniform(0, 5, (n, 2)), np.ones((n, 1)),
                        rng.uniform(-np.pi, np.pi, (n, 1))], 1)
    b = a.copy()
    b[:, :2] += rng.uniform(-5, 5, (n, 2))
    b[:, 6] = np.where(rng.random(n) < 0.3, a[:, 6], rng.uniform(-np.pi, np.pi, n))
    touch = np.arange(0, n, 10)  # axis-aligned neighbours sharing an edge exactly
    a[touch, 6], b[touch, 6] = 0.0, 0.0
    b[touch, 0], b[touch, 1] = a[touch, 0] + (a[touch, 3] + b[touch, 3]) / 2, a[touch, 1]
    ca, cb = box_corners_bev(a), box_corners_bev(b)
    verdict = quad_overlap(ca, cb)
    truth = shapely.intersects(shapely.polygons(ca), shapely.polygons(cb))
    assert (truth[verdict == 1]).all() and (~truth[verdict == -1]).all()
    assert (verdict[touch] == 0).all() and (verdict == 1).sum() > 100 and (verdict == -1).sum() > 100
