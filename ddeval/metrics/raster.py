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

from typing import Optional

import numpy as np

from ddeval.ranges import expand_ranges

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


def _line_setup(p0: np.ndarray, p1: np.ndarray, w: int, h: int) -> tuple:
    """OpenCV's clipped, left-to-right ``LineIterator`` set-up of (E, 2) segments.

    Returns (keep (E,) bool: some part is in the image, start (E, 2), major (E,), minor (E,), y_major (E,) bool,
    sy (E,) +-1); pixel k = 0..major is (start_x + k, start_y + sy m_k) for an x-major line and (start_x + m_k,
    start_y + sy k) for a y-major one, m_k = :func:`_minor_steps`.
    """
    out = _outside(p0, p1, w, h)
    c0, c1, inside = _clip_lines(p0, p1, w, h)
    keep = ~out | inside
    p0 = np.where(out[:, None], c0, p0)
    p1 = np.where(out[:, None], c1, p1)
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
    return keep, start, major, minor, y_major, sy


def _minor_steps(k: np.ndarray, major: np.ndarray, minor: np.ndarray) -> np.ndarray:
    """Minor-axis steps m_k after k major steps of the Bresenham iterator (error ``major - 2 minor``, step while
    negative): m_k = max(0, ceil((2 minor k - major) / (2 major))), the closed form of the iteration."""
    num = 2 * minor * k - major
    den = np.maximum(2 * major, 1)
    return np.maximum(0, -((-num) // den))


def _segments(p0: np.ndarray, p1: np.ndarray, e_img: np.ndarray, flat: np.ndarray, shape: tuple) -> None:
    """OpenCV 8-connected ``LineIterator`` (clipped, left to right) over (E, 2) segments; paints their pixels."""
    _, h, w = shape
    keep, start, major, minor, y_major, sy = _line_setup(p0, p1, w, h)
    start, major, minor, y_major, sy, e_img = (a[keep] for a in (start, major, minor, y_major, sy, e_img))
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


def _edge_table(verts: np.ndarray, w: int, h: int) -> tuple:
    """OpenCV's scan-line edges of (B, K, 2) polygons, built from the clipped outline end points where an end point
    is off the image: (xtop, dxf, ytop, ybot), each (B, K) int64, x in 16.16 fixed point; edge k runs
    ``v[k-1] -> v[k]`` over rows ytop <= y < ybot (none when ytop == ybot)."""
    b, k = verts.shape[:2]
    p0 = np.roll(verts, 1, axis=1).reshape(-1, 2)
    p1 = verts.reshape(-1, 2)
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
    ytop = np.minimum(p0[:, 1], p1[:, 1]).reshape(b, k)
    ybot = np.maximum(p0[:, 1], p1[:, 1]).reshape(b, k)
    return xtop.reshape(b, k), dxf.reshape(b, k), ytop, ybot


def _spans(edges: tuple, y: np.ndarray, w: int, h: int) -> tuple:
    """Scan-line spans of polygons at rows y (B, R): per pair of sorted active edges, (ok, x1, x2), each
    (B, R, K // 2); x1 = ceil(left), x2 = floor(right), clipped to [0, w - 1]; ok False where there is no span."""
    xtop, dxf, ytop, ybot = edges
    k = xtop.shape[1]
    yy = y[:, :, None]
    active = (yy >= ytop[:, None, :]) & (yy < ybot[:, None, :]) & (ytop != ybot)[:, None, :]
    xs = xtop[:, None, :] + (yy - ytop[:, None, :]) * dxf[:, None, :]
    big = np.iinfo(np.int64).max // 2
    xs = np.sort(np.where(active, xs, big), axis=-1)
    cnt = active.sum(-1)
    oks, x1s, x2s = [], [], []
    for pair in range(k // 2):
        ok = cnt >= 2 * (pair + 1)
        x1 = (xs[..., 2 * pair] + _ONE - 1) >> _SHIFT  # ceil of the left edge
        x2 = xs[..., 2 * pair + 1] >> _SHIFT  # floor of the right edge
        ok &= (x1 <= x2) & (x1 < w) & (x2 >= 0) & (y >= 0) & (y < h)
        oks.append(ok)
        x1s.append(np.clip(x1, 0, w - 1))
        x2s.append(np.clip(x2, 0, w - 1))
    return np.stack(oks, -1), np.stack(x1s, -1), np.stack(x2s, -1)


def _scanline(verts: np.ndarray, img: np.ndarray, flat: np.ndarray, shape: tuple) -> None:
    """OpenCV's fixed-point scan-line fill of each polygon (spans between sorted active edges, pairwise)."""
    n, h, w = shape
    ymin = verts[..., 1].min(axis=1)
    nrows = int((verts[..., 1].max(axis=1) - ymin).max(initial=0))
    if nrows == 0:
        return
    y = ymin[:, None] + np.arange(nrows)[None, :]  # (B, R)
    ok, x1, x2 = _spans(_edge_table(verts, w, h), y, w, h)
    flat_w = w + 1
    base = ((img[:, None] * h + y) * flat_w)[..., None]
    size = n * h * flat_w + 1
    diff = (np.bincount((base + x1)[ok], minlength=size)
            - np.bincount((base + x2 + 1)[ok], minlength=size)).astype(np.int32)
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


# ------------------------------------------------------------------------------------ windowed evaluation
def _pairs(key: np.ndarray, q_key: np.ndarray) -> tuple:
    """All (query, shape) index pairs with equal keys: (query index (P,), shape index (P,))."""
    order = np.argsort(key, kind="stable")
    lo = np.searchsorted(key[order], q_key, side="left")
    cnt = np.searchsorted(key[order], q_key, side="right") - lo
    qi, rows = expand_ranges(lo, cnt)
    return qi, order[rows]


def _paint_outline(win: np.ndarray, p0: np.ndarray, p1: np.ndarray, owner: np.ndarray, r0: np.ndarray,
                   c0: np.ndarray, hh: int, ww: int, w: int, h: int) -> None:
    """Paint into the windows ``owner`` (E,) the pixels of segments p0 -> p1 (E, 2) that fall inside them, as
    OpenCV's line iterator draws them on the whole (h, w) image (clipped, left to right, closed-form steps)."""
    keep, start, major, minor, y_major, sy = _line_setup(p0, p1, w, h)
    wr0, wc0 = r0[owner], c0[owner]
    # first major step that can reach the window, then one step per window cell along the major axis
    k0 = np.where(y_major, np.where(sy > 0, wr0 - start[:, 1], start[:, 1] - (wr0 + hh - 1)), wc0 - start[:, 0])
    k = k0[:, None] + np.arange(max(hh, ww))[None, :]
    live = keep[:, None] & (k >= 0) & (k <= major[:, None])
    kc = np.clip(k, 0, major[:, None])
    m = _minor_steps(kc, major[:, None], minor[:, None])
    row = np.where(y_major[:, None], start[:, 1:2] + sy[:, None] * kc, start[:, 1:2] + sy[:, None] * m)
    col = np.where(y_major[:, None], start[:, 0:1] + m, start[:, 0:1] + kc)
    lr, lc = row - wr0[:, None], col - wc0[:, None]
    live &= (lr >= 0) & (lr < hh) & (lc >= 0) & (lc < ww) & (row >= 0) & (row < h) & (col >= 0) & (col < w)
    win[((owner[:, None] * hh + lr) * ww + lc)[live]] = True


def _paint_fill(win: np.ndarray, verts: np.ndarray, owner: np.ndarray, r0: np.ndarray, c0: np.ndarray, hh: int,
                ww: int, w: int, h: int) -> None:
    """Paint into the windows ``owner`` (P,) the scan-line spans of polygons (P, K, 2) on the window rows."""
    y = r0[owner][:, None] + np.arange(hh)[None, :]  # (P, hh)
    ok, x1, x2 = _spans(_edge_table(verts, w, h), y, w, h)  # (P, hh, K // 2)
    wc0 = c0[owner][:, None, None]
    x1, x2 = np.maximum(x1, wc0) - wc0, np.minimum(x2, wc0 + ww - 1) - wc0
    ok &= x1 <= x2
    base = ((owner[:, None] * hh + np.arange(hh)[None, :]) * ww)[..., None]  # (P, hh, 1) window row starts
    start, length = (base + x1)[ok], (x2 - x1 + 1)[ok]
    if len(start):  # every cell of every span: start + 0 .. length - 1
        win[expand_ranges(start, length)[1]] = True


def query_windows(q_row: np.ndarray, q_col: np.ndarray) -> tuple:
    """Windows of (Q, K) query cells: (r0 (Q,), c0 (Q,), hh, ww), the cells' bounding boxes at one common size."""
    r0, c0 = q_row.min(axis=1), q_col.min(axis=1)
    hh = int((q_row.max(axis=1) - r0).max(initial=0)) + 1
    ww = int((q_col.max(axis=1) - c0).max(initial=0)) + 1
    return r0, c0, hh, ww


def cells_covered(image_hw: tuple, shapes: np.ndarray, key: np.ndarray, q_key: np.ndarray, q_row: np.ndarray,
                  q_col: np.ndarray, fill: bool = True, windows: Optional[tuple] = None) -> np.ndarray:
    """Whether given cells of images are painted, without painting the images: (Q, K) bool.

    Image ``j`` is what ``fill_quads`` (``fill=True``: ``shapes`` (B, 4, 2) quads, x = column, y = row) or
    ``draw_lines`` (``fill=False``: ``shapes`` (B, 2, 2) segments p0, p1) draws from the shapes with ``key == j``
    on an (H, W) = ``image_hw`` image. Query q asks for cells (``q_row[q]``, ``q_col[q]``) (K each, inside the
    image) of image ``q_key[q]``. Only the shapes whose bounding box meets a query's window (the bounding box of its
    K cells) are rasterised, and only on the rows and columns of that window, with OpenCV's arithmetic on the whole
    image (clipping included), so every answer equals a lookup in the full image. ``windows``: the queries'
    :func:`query_windows`, when the caller already has them.
    """
    h, w = image_hw
    q = len(q_key)
    r0, c0, hh, ww = query_windows(q_row, q_col) if windows is None else windows
    win = np.zeros(q * hh * ww, dtype=bool)
    shapes = np.asarray(shapes, dtype=np.int64)
    if len(shapes) and q:
        qi, si = _pairs(np.asarray(key, dtype=np.int64), np.asarray(q_key, dtype=np.int64))
        lo, hi = shapes[:, 0].copy(), shapes[:, 0].copy()  # (B, 2) bounding boxes (x, y)
        for j in range(1, shapes.shape[1]):
            np.minimum(lo, shapes[:, j], out=lo)
            np.maximum(hi, shapes[:, j], out=hi)
        near = ((lo[si, 0] <= c0[qi] + ww - 1) & (hi[si, 0] >= c0[qi])
                & (lo[si, 1] <= r0[qi] + hh - 1) & (hi[si, 1] >= r0[qi]))
        qi, si = qi[near], si[near]
        sel = shapes[si]
        if fill:
            p0 = np.roll(sel, 1, axis=1).reshape(-1, 2)
            _paint_outline(win, p0, sel.reshape(-1, 2), np.repeat(qi, sel.shape[1]), r0, c0, hh, ww, w, h)
            _paint_fill(win, sel, qi, r0, c0, hh, ww, w, h)
        else:
            _paint_outline(win, sel[:, 0], sel[:, 1], qi, r0, c0, hh, ww, w, h)
    return win[(np.arange(q)[:, None] * hh + (q_row - r0[:, None])) * ww + (q_col - c0[:, None])]
