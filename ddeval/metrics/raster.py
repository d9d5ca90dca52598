"""Vectorised emulation of OpenCV's ``cv2.fillPoly(img, [quad], 1)`` for many integer quadrilaterals at once.

The grid protocols (ST-P3, VAD, UniAD, BEV-Planner) rasterise every obstacle box with one ``cv2.fillPoly`` call per
box. This module reproduces that rasterisation without a Python loop over boxes:

* the outline: OpenCV draws each edge ``v[i-1] -> v[i]`` with its 8-connected ``LineIterator`` (left to right,
  Bresenham error term ``err = dx - 2 dy``);
* the interior: OpenCV's scan-line fill in 16.16 fixed point (``x = x_top << 16``, ``dx = ((x1 - x0) << 16) /
  (y1 - y0)`` truncated toward zero, rows ``y0 <= y < y1`` per edge, spans from ``ceil(x_left)`` to
  ``floor(x_right)``), as in OpenCV 4.11.

Edges that leave the image are clipped first with OpenCV's ``clipLine`` (integer / double arithmetic reproduced), and
OpenCV then builds both the outline and the scan-line edge from the clipped end points; this is reproduced too, so
boxes straddling the grid border give the same pixels. Tests compare with ``cv2.fillPoly`` when OpenCV is installed.
"""
from __future__ import annotations

import numpy as np

_SHIFT = 16
_ONE = 1 << _SHIFT


def _trunc_div(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """C-style integer division (toward zero) of int64 arrays; ``b`` must be non-zero where used."""
    q = np.abs(a) // np.maximum(np.abs(b), 1)
    return np.where((a < 0) ^ (b < 0), -q, q)


def _paint(flat: np.ndarray, img: np.ndarray, row: np.ndarray, col: np.ndarray, shape: tuple) -> None:
    """Set ``flat[img, row, col] = True`` for the in-image entries (flat is a raveled (n, H, W) bool grid)."""
    n, h, w = shape
    ok = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    idx = (img[ok] * h + row[ok]) * w + col[ok]
    flat[np.unique(idx)] = True


def _clip_lines(p0: np.ndarray, p1: np.ndarray, w: int, h: int) -> tuple:
    """OpenCV ``clipLine(Size(w, h), p0, p1)`` on (E, 2) int64 end points: (clipped p0, clipped p1, inside)."""
    x1, y1 = p0[:, 0].copy(), p0[:, 1].copy()
    x2, y2 = p1[:, 0].copy(), p1[:, 1].copy()
    right, bottom = w - 1, h - 1

    def code(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return (x < 0) * 1 + (x > right) * 2 + (y < 0) * 4 + (y > bottom) * 8

    c1, c2 = code(x1, y1), code(x2, y2)
    work = ((c1 & c2) == 0) & ((c1 | c2) != 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        m = work & ((c1 & 12) != 0)
        a = np.where(c1 < 8, 0, bottom)
        x1 = np.where(m, x1 + np.trunc((a - y1).astype(float) * (x2 - x1) / (y2 - y1)).astype(np.int64), x1)
        y1 = np.where(m, a, y1)
        c1 = np.where(m, (x1 < 0) * 1 + (x1 > right) * 2, c1)
        m = work & ((c2 & 12) != 0)
        a = np.where(c2 < 8, 0, bottom)
        x2 = np.where(m, x2 + np.trunc((a - y2).astype(float) * (x2 - x1) / (y2 - y1)).astype(np.int64), x2)
        y2 = np.where(m, a, y2)
        c2 = np.where(m, (x2 < 0) * 1 + (x2 > right) * 2, c2)
        work2 = work & ((c1 & c2) == 0) & ((c1 | c2) != 0)
        m = work2 & (c1 != 0)
        a = np.where(c1 == 1, 0, right)
        y1 = np.where(m, y1 + np.trunc((a - x1).astype(float) * (y2 - y1) / (x2 - x1)).astype(np.int64), y1)
        x1 = np.where(m, a, x1)
        c1 = np.where(m, 0, c1)
        m = work2 & (c2 != 0)
        a = np.where(c2 == 1, 0, right)
        y2 = np.where(m, y2 + np.trunc((a - x2).astype(float) * (y2 - y1) / (x2 - x1)).astype(np.int64), y2)
        x2 = np.where(m, a, x2)
        c2 = np.where(m, 0, c2)
    return np.stack([x1, y1], -1), np.stack([x2, y2], -1), (c1 | c2) == 0


def _outside(p0: np.ndarray, p1: np.ndarray, w: int, h: int) -> np.ndarray:
    """OpenCV's test for "an end point is off the image" (unsigned comparisons)."""
    return ((p0[:, 0] < 0) | (p0[:, 0] >= w) | (p1[:, 0] < 0) | (p1[:, 0] >= w)
            | (p0[:, 1] < 0) | (p0[:, 1] >= h) | (p1[:, 1] < 0) | (p1[:, 1] >= h))


def _outline(verts: np.ndarray, img: np.ndarray, flat: np.ndarray, shape: tuple) -> None:
    """Walk every polygon edge ``v[i-1] -> v[i]`` with OpenCV's line iterator and paint its pixels."""
    p0 = np.roll(verts, 1, axis=1).reshape(-1, 2)  # v[i-1]
    p1 = verts.reshape(-1, 2)  # v[i]
    _segments(p0, p1, np.repeat(img, verts.shape[1]), flat, shape)


def draw_lines(shape: tuple, img: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """``cv2.line(grid[img[i]], p0[i], p1[i], 1, thickness=1)`` for all i; (E, 2) int points (x = col, y = row)."""
    flat = np.zeros(int(np.prod(shape)), dtype=bool)
    if len(p0):
        _segments(np.asarray(p0, np.int64), np.asarray(p1, np.int64), np.asarray(img, np.int64), flat, shape)
    return flat.reshape(shape)


def _segments(p0: np.ndarray, p1: np.ndarray, e_img: np.ndarray, flat: np.ndarray, shape: tuple) -> None:
    """OpenCV 8-connected ``LineIterator`` (clipped, left to right) over (E, 2) segments; paints their pixels."""
    _, h, w = shape
    out = _outside(p0, p1, w, h)
    c0, c1, inside = _clip_lines(p0, p1, w, h)
    keep = ~out | inside
    p0 = np.where(out[:, None], c0, p0)[keep]
    p1 = np.where(out[:, None], c1, p1)[keep]
    e_img = e_img[keep]
    swap = p0[:, 0] > p1[:, 0]  # leftToRight: always start at the smaller x
    start = np.where(swap[:, None], p1, p0)
    end = np.where(swap[:, None], p0, p1)
    adx = end[:, 0] - start[:, 0]
    dy = end[:, 1] - start[:, 1]
    sy = np.where(dy < 0, -1, 1)
    ady = np.abs(dy)
    y_major = ady > adx
    major = np.where(y_major, ady, adx)
    minor = np.where(y_major, adx, ady)
    err = major - 2 * minor
    m = np.zeros_like(major)
    rows, cols, imgs = [start[:, 1]], [start[:, 0]], [e_img]
    for k in range(1, int(major.max(initial=0)) + 1):
        live = k <= major
        step = err < 0
        err = err - 2 * minor + 2 * major * step
        m = m + step
        r = np.where(y_major, start[:, 1] + sy * k, start[:, 1] + sy * m)
        c = np.where(y_major, start[:, 0] + m, start[:, 0] + k)
        rows.append(r[live])
        cols.append(c[live])
        imgs.append(e_img[live])
    _paint(flat, np.concatenate(imgs), np.concatenate(rows), np.concatenate(cols), shape)


def _scanline(verts: np.ndarray, img: np.ndarray, flat: np.ndarray, shape: tuple) -> None:
    """OpenCV's fixed-point scan-line fill of each polygon (spans between sorted active edges, pairwise)."""
    n, h, w = shape
    b, k = verts.shape[:2]
    p0 = np.roll(verts, 1, axis=1).reshape(-1, 2)
    p1 = verts.reshape(-1, 2)
    # OpenCV builds the edge from the clipped outline end points when an end point is off the image.
    out = _outside(p0, p1, w, h)
    t0, t1, _ = _clip_lines(p0, p1, w, h)
    t0 = np.where(out[:, None], t0, p0)
    t1 = np.where(out[:, None], t1, p1)
    use_clip_y = out & (t0[:, 1] != t1[:, 1])
    c0y = np.where(use_clip_y, t0[:, 1], p0[:, 1])
    c1y = np.where(use_clip_y, t1[:, 1], p1[:, 1])
    c0x, c1x = t0[:, 0] << _SHIFT, t1[:, 0] << _SHIFT
    flat_edge = p0[:, 1] != p1[:, 1]
    dxf = _trunc_div(c1x - c0x, np.where(flat_edge, c1y - c0y, 1))
    down = p0[:, 1] < p1[:, 1]
    xtop = np.where(down, c0x + (p0[:, 1] - c0y) * dxf, c1x + (p1[:, 1] - c1y) * dxf)
    ytop = np.minimum(p0[:, 1], p1[:, 1]).reshape(b, k)  # (B, K)
    ybot = np.maximum(p0[:, 1], p1[:, 1]).reshape(b, k)
    xtop, dxf = xtop.reshape(b, k), dxf.reshape(b, k)
    ymin = verts[..., 1].min(axis=1)
    nrows = int((verts[..., 1].max(axis=1) - ymin).max(initial=0))
    if nrows == 0:
        return
    y = ymin[:, None] + np.arange(nrows)[None, :]  # (B, R)
    yy = y[:, :, None]
    active = (yy >= ytop[:, None, :]) & (yy < ybot[:, None, :]) & (ytop != ybot)[:, None, :]
    xs = xtop[:, None, :] + (yy - ytop[:, None, :]) * dxf[:, None, :]
    big = np.iinfo(np.int64).max // 2
    xs = np.sort(np.where(active, xs, big), axis=-1)
    cnt = active.sum(-1)
    flat_w = w + 1
    starts, stops = [], []
    for pair in range(k // 2):
        ok = cnt >= 2 * (pair + 1)
        x1 = (xs[..., 2 * pair] + _ONE - 1) >> _SHIFT  # ceil of the left edge
        x2 = xs[..., 2 * pair + 1] >> _SHIFT  # floor of the right edge
        ok &= (x1 <= x2) & (x1 < w) & (x2 >= 0) & (y >= 0) & (y < h)
        x1 = np.clip(x1, 0, w - 1)[ok]
        x2 = np.clip(x2, 0, w - 1)[ok]
        base = (np.broadcast_to(img[:, None], y.shape)[ok] * h + y[ok]) * flat_w
        starts.append(base + x1)
        stops.append(base + x2 + 1)
    size = n * h * flat_w + 1
    diff = (np.bincount(np.concatenate(starts), minlength=size)
            - np.bincount(np.concatenate(stops), minlength=size)).astype(np.int32)
    filled = np.cumsum(diff[:-1].reshape(n * h, flat_w), axis=1)[:, :w] > 0
    flat |= filled.reshape(-1)


def fill_quads(shape: tuple, img: np.ndarray, verts: np.ndarray) -> np.ndarray:
    """Rasterise integer quadrilaterals as ``cv2.fillPoly(grid[img[i]], [verts[i]], 1)`` would, for all i.

    Args:
        shape: (n_img, H, W) of the output grids.
        img: (B,) int, which grid each polygon is drawn into.
        verts: (B, 4, 2) int vertices in OpenCV order (x = column, y = row).

    Returns:
        (n_img, H, W) bool grids.
    """
    flat = np.zeros(int(np.prod(shape)), dtype=bool)
    verts = np.asarray(verts, dtype=np.int64)
    img = np.asarray(img, dtype=np.int64)
    if len(verts):
        _outline(verts, img, flat, shape)
        _scanline(verts, img, flat, shape)
    return flat.reshape(shape)
