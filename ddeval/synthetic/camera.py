"""Pinhole camera simulator for the synthetic nuScenes-format dataset.

Renders one RGB image (and a per-pixel instance map) of the procedural world through a nuScenes calibration:
``K`` (3x3 intrinsics) and ``cam2global`` (4x4, camera -> global).  The camera frame is the nuScenes / OpenCV
optical frame: x right, y down, z forward.  The ground is the plane z = 0 of the global frame.

How it works (exact geometry, no ray marching):

* ``prepare_ground(layers)`` turns a city's :class:`MapLayers` into flat ground polygons once per city: area layers
  (drivable surface, city blocks, walkways, stop lines) as they are, and every painted line as small world-space
  quads: dashed lane dividers (3 m on / 5 m off), solid yellow road
  dividers, bright curbs along the road boundaries, zebra stripes inside every ped crossing.
* ``render_camera`` paints, per image: a sky gradient; an "infinite" ground quad (so the horizon is exact); the
  ground layers in a fixed order, each polygon clipped against a near plane in camera coordinates
  (Sutherland-Hodgman) and filled with ``cv2.fillPoly`` at 1/16 pixel precision; contact shadows of the boxes; then
  every cuboid's front-facing faces, each rasterised with its exact per-pixel inverse depth (1/z is affine in the
  pixel coordinates over a plane) into an inverse-depth buffer, so occlusion between objects is exact.  The ground
  never occludes an object (the camera is above the ground).  Finally mild sensor noise and an exposure jitter.

Pixel convention: pixel (row v, column u) has its centre at image coordinates (u, v) (OpenCV), so a point X_cam
projects to ``(K @ X_cam)[:2] / X_cam[2]`` and lands in pixel ``round(u), round(v)``.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from ddeval.ranges import expand_ranges
from ddeval.synthetic.primitives import Cuboids, MapLayers

# ---------------------------------------------------------------------------------------------------------------
# Appearance (RGB, uint8 scale)

SKY_TOP = np.array([96, 146, 214], np.float32)
SKY_HORIZON = np.array([196, 214, 236], np.float32)
GROUND_COLOURS: dict[str, tuple[int, int, int]] = {
    "base": (118, 112, 92),  # bare ground outside the map
    "drivable": (72, 72, 76),  # asphalt
    "blocks": (78, 122, 66),  # grass / scenery behind the sidewalks
    "walkways": (168, 166, 158),  # concrete
    "crossing_stripes": (236, 236, 232),
    "stop_lines": (240, 240, 236),
    "lane_dashes": (226, 226, 222),
    "road_dividers": (232, 186, 36),  # yellow
    "road_boundaries": (214, 214, 204),  # curb stone, bright
    "shadows": (34, 34, 38),
}
#: Base colour per class; matched by the first prefix of the nuScenes category name that fits.
CLASS_COLOURS: tuple[tuple[str, tuple[int, int, int]], ...] = (
    ("vehicle.car", (30, 90, 215)),  # blue
    ("vehicle.truck", (150, 210, 40)),  # lime
    ("vehicle.bus", (205, 35, 35)),  # red
    ("vehicle.trailer", (135, 82, 40)),  # brown
    ("vehicle.construction", (245, 212, 0)),  # yellow
    ("vehicle.motorcycle", (145, 55, 215)),  # purple
    ("vehicle.bicycle", (0, 205, 205)),  # cyan
    ("human.pedestrian", (240, 70, 170)),  # pink
    ("movable_object.barrier", (240, 240, 240)),  # white
    ("movable_object.trafficcone", (255, 110, 0)),  # orange
    ("animal", (120, 70, 20)),
)
DEFAULT_CLASS_COLOUR = (128, 128, 128)
#: Fixed light direction (global frame, towards the light): sets the face shading and the contact shadows.
LIGHT_DIR = np.array([0.35, 0.25, 0.90]) / np.linalg.norm([0.35, 0.25, 0.90])

# Box corners in the box frame (x along the length, y along the width, z up), the nuScenes devkit order.
_CORNER_SIGNS = np.array(
    [[1, 1, 1], [1, -1, 1], [1, -1, -1], [1, 1, -1], [-1, 1, 1], [-1, -1, 1], [-1, -1, -1], [-1, 1, -1]], float
)
# Faces: corner indices and outward normal (box frame): front (+x), back, left (+y), right, top, bottom.
_FACES = np.array([[0, 1, 2, 3], [4, 5, 6, 7], [0, 3, 7, 4], [1, 2, 6, 5], [0, 1, 5, 4], [3, 2, 6, 7]])
_FACE_NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
_FRONT, _BACK = 0, 1

_SHIFT = 4  # fillPoly sub-pixel bits
_SCALE = float(1 << _SHIFT)


# ---------------------------------------------------------------------------------------------------------------
# Per-city preparation


@dataclass
class GroundLayer:
    """One flat ground layer: polygons (global frame, z = 0) filled with one colour.

    verts: (V, 2) all vertices, polygon after polygon; starts: (P + 1,) offsets into verts;
    centre: (P, 2) and radius: (P,) bounding circles for distance culling (metres).
    disjoint: polygons never overlap, so they can be filled in one ``cv2.fillPoly`` call (even-odd rule).
    """

    name: str
    colour: tuple[int, int, int]
    verts: np.ndarray
    starts: np.ndarray
    centre: np.ndarray
    radius: np.ndarray
    disjoint: bool

    def __len__(self) -> int:
        return int(self.starts.shape[0] - 1)


@dataclass
class PreparedGround:
    """A city's ground, ready to render many images (build it with :func:`prepare_ground`)."""

    layers: list[GroundLayer]
    _cache: dict[tuple, np.ndarray] = field(default_factory=dict, repr=False)

    def background(self, width: int, height: int) -> np.ndarray:
        """Sky gradient (H, W, 3) uint8, cached per image size (image-row based; the ground covers what is below)."""
        key = ("sky", int(width), int(height))
        if key not in self._cache:
            rows = np.linspace(0.0, 1.0, height, dtype=np.float32)[:, None] ** 0.7
            sky = SKY_TOP[None] * (1 - rows) + SKY_HORIZON[None] * rows  # (H, 3)
            img = np.broadcast_to(sky[:, None, :], (height, width, 3)).astype(np.uint8)
            self._cache[key] = np.ascontiguousarray(img)
        return self._cache[key]

    def noise_tile(self, width: int, height: int, std: float) -> np.ndarray:
        """Grey sensor-noise tile (H + 64, W + 64, 3) int16 with standard deviation ``std`` grey levels, cached.

        Made from a fixed seed: it is part of the renderer; each image takes a window at an rng-drawn offset.
        """
        key = ("noise", int(width), int(height), float(std))
        if key not in self._cache:
            gen = np.random.default_rng(12345)
            noise = gen.normal(0.0, 1.0, (height + 64, width + 64)).astype(np.float32)
            noise = cv2.GaussianBlur(noise, (3, 3), 0.6)
            noise *= std / max(float(noise.std()), 1e-6)
            self._cache[key] = np.ascontiguousarray(np.round(noise).astype(np.int16)[..., None].repeat(3, axis=2))
        return self._cache[key]


def _layer_from_polygons(name: str, polys: Sequence[np.ndarray], disjoint: bool) -> GroundLayer:
    """Pack (n_i, 2) polygons into a :class:`GroundLayer` (empty polygons and ones with < 3 vertices dropped)."""
    polys = [np.asarray(p, np.float64)[:, :2] for p in polys if p is not None and len(p) >= 3]
    if polys:
        verts = np.concatenate(polys, axis=0)
        counts = np.array([len(p) for p in polys])
        centre = np.stack([0.5 * (p.min(0) + p.max(0)) for p in polys])
        radius = np.array([np.linalg.norm(p - c, axis=1).max() for p, c in zip(polys, centre)])
    else:
        verts, counts, centre, radius = np.zeros((0, 2)), np.zeros(0, int), np.zeros((0, 2)), np.zeros(0)
    starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return GroundLayer(name, GROUND_COLOURS[name], verts, starts, centre, radius, disjoint)


def _dedupe(line: np.ndarray, closed: bool) -> np.ndarray:
    """Drop consecutive duplicate vertices (and the repeated first vertex of a closed ring)."""
    line = np.asarray(line, np.float64)[:, :2]
    keep = np.ones(len(line), bool)
    keep[1:] = np.linalg.norm(np.diff(line, axis=0), axis=1) > 1e-9
    line = line[keep]
    if closed and len(line) > 1 and np.linalg.norm(line[0] - line[-1]) <= 1e-9:
        line = line[:-1]
    return line


def _resample(line: np.ndarray, max_seg: float, closed: bool) -> np.ndarray:
    """Insert vertices so that no segment is longer than ``max_seg`` metres; (n, 2) -> (n', 2)."""
    pts = np.concatenate([line, line[:1]]) if closed else line
    out = [pts[:1]]
    for i in range(len(pts) - 1):
        a, b = pts[i], pts[i + 1]
        k = max(1, int(np.ceil(np.linalg.norm(b - a) / max_seg)))
        t = np.arange(1, k + 1)[:, None] / k
        out.append(a + t * (b - a))
    res = np.concatenate(out)
    return res[:-1] if closed else res


def strip_quads(line: np.ndarray, width: float, closed: bool = False, max_seg: float = 10.0) -> np.ndarray:
    """A painted strip of ``width`` metres centred on a polyline, as mitred quads that tile it without overlap.

    line: (n, 2) global polyline (a closed ring may repeat its first vertex). Returns (Q, 4, 2) quads, one per
    segment after resampling to segments of at most ``max_seg`` metres.
    """
    p = _dedupe(line, closed)
    if len(p) < 2:
        return np.zeros((0, 4, 2))
    closed = closed and len(p) >= 3
    p = _resample(p, max_seg, closed)
    q = np.roll(p, -1, axis=0) if closed else p[1:]
    a = p if closed else p[:-1]
    t = q - a
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    n = np.stack([-t[:, 1], t[:, 0]], axis=1)  # left normal per segment (S, 2)
    if closed:
        n_prev = np.roll(n, 1, axis=0)  # the segment ending at vertex i
        n_next = n
    else:
        n_prev = np.concatenate([n[:1], n])
        n_next = np.concatenate([n, n[-1:]])
    m = n_prev + n_next
    m /= np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-12)
    cos_half = np.clip(np.sum(m * n_next, axis=1, keepdims=True), 0.3, 1.0)  # mitre limit
    off = m * (0.5 * width / cos_half)  # (n, 2)
    i0 = np.arange(len(a))
    i1 = (i0 + 1) % len(p)
    return np.stack([p[i0] + off[i0], p[i1] + off[i1], p[i1] - off[i1], p[i0] - off[i0]], axis=1)


def dash_polylines(line: np.ndarray, on: float = 3.0, off: float = 5.0, start: float = 1.0,
                   end_margin: float = 1.0) -> list[np.ndarray]:
    """Cut a polyline into dashes: [start + k (on + off), + on] along its arc length, whole dashes only.

    line: (n, 2); returns (m_i, 2) polylines.
    """
    p = _dedupe(line, closed=False)
    if len(p) < 2:
        return []
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    length = s[-1]
    fits = length - end_margin >= start + on
    n_dash = int(np.floor((length - end_margin - start - on) / (on + off))) + 1 if fits else 0
    out = []
    for k in range(max(n_dash, 0)):
        a, b = start + k * (on + off), start + k * (on + off) + on
        inner = (s > a) & (s < b)
        ss = np.concatenate([[a], s[inner], [b]])
        out.append(np.stack([np.interp(ss, s, p[:, 0]), np.interp(ss, s, p[:, 1])], axis=1))
    return out


def zebra_stripes(crossing: np.ndarray, stripe: float = 0.5, gap: float = 0.5, margin: float = 0.2) -> list[np.ndarray]:
    """White bars of a zebra crossing: ``stripe`` m wide, ``gap`` m apart along the crossing's long axis,
    spanning its short axis (minus ``margin``), clipped to the crossing polygon. crossing: (n, 2)."""
    from shapely.geometry import Polygon

    poly = Polygon(np.asarray(crossing, np.float64)[:, :2])
    if not poly.is_valid or poly.area <= 0:
        return []
    rect = np.asarray(poly.minimum_rotated_rectangle.exterior.coords)[:4]
    e0, e1 = rect[1] - rect[0], rect[2] - rect[1]
    u = e0 if np.linalg.norm(e0) >= np.linalg.norm(e1) else e1
    u = u / np.linalg.norm(u)
    v = np.array([-u[1], u[0]])
    pts = np.asarray(poly.exterior.coords)
    su, sv = pts @ u, pts @ v
    length = su.max() - su.min()
    n = max(1, int(np.floor((length + gap) / (stripe + gap))))
    s0 = su.min() + 0.5 * (length - (n * stripe + (n - 1) * gap))
    out = []
    for k in range(n):
        a, b = s0 + k * (stripe + gap), s0 + k * (stripe + gap) + stripe
        c, d = sv.min() + margin, sv.max() - margin
        bar = Polygon([a * u + c * v, b * u + c * v, b * u + d * v, a * u + d * v]).intersection(poly)
        for g in getattr(bar, "geoms", [bar]):
            if g.geom_type == "Polygon" and g.area > 1e-4:
                out.append(np.asarray(g.exterior.coords)[:-1])
    return out


def prepare_ground(
    layers: MapLayers,
    *,
    lane_width: float = 0.15,
    dash_on: float = 3.0,
    dash_off: float = 5.0,
    divider_width: float = 0.2,
    curb_width: float = 0.3,
    stripe_width: float = 0.5,
    stripe_gap: float = 0.5,
) -> PreparedGround:
    """Build the renderable ground of one city (do it once per city, reuse it for every image).

    All widths and lengths in metres, global frame. Layer order (later paints over earlier): drivable, blocks,
    blocks, zebra stripes, stop lines, lane dashes, road dividers, road boundaries (curbs).
    """
    dashes = [q for line in layers.lane_dividers for d in dash_polylines(line, dash_on, dash_off)
              for q in strip_quads(d, lane_width)]
    dividers = [q for line in layers.road_dividers for q in strip_quads(line, divider_width)]
    curbs = []
    for line in layers.road_boundaries:
        line = np.asarray(line, np.float64)
        closed = len(line) > 2 and np.linalg.norm(line[0, :2] - line[-1, :2]) <= 1e-9
        curbs.extend(strip_quads(line, curb_width, closed=closed))
    stripes = [s for c in layers.ped_crossings for s in zebra_stripes(c, stripe_width, stripe_gap)]
    return PreparedGround([
        _layer_from_polygons("drivable", layers.drivable, disjoint=False),
        _layer_from_polygons("walkways", layers.walkways, disjoint=False),
        _layer_from_polygons("blocks", layers.blocks, disjoint=False),
        _layer_from_polygons("crossing_stripes", stripes, disjoint=True),
        _layer_from_polygons("stop_lines", layers.stop_lines, disjoint=False),
        _layer_from_polygons("lane_dashes", dashes, disjoint=True),
        _layer_from_polygons("road_dividers", dividers, disjoint=True),
        _layer_from_polygons("road_boundaries", curbs, disjoint=True),
    ])


# ---------------------------------------------------------------------------------------------------------------
# Geometry helpers


def clip_polygon(poly: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    """Sutherland-Hodgman: keep the part of a convex or concave polygon where ``poly @ normal + offset >= 0``.

    poly: (k, 3) vertices in order; returns (k', 3) (k' may be 0).
    """
    s = poly @ normal + offset
    nxt = np.roll(poly, -1, axis=0)
    s_n = np.roll(s, -1)
    inside = s >= 0
    cross = inside != (s_n >= 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(cross, s / (s - s_n), 0.0)
    inter = poly + t[:, None] * (nxt - poly)
    out = np.stack([poly, inter], axis=1).reshape(-1, 3)
    return out[np.stack([inside, cross], axis=1).reshape(-1)]


def _project(K: np.ndarray, pts_cam: np.ndarray) -> np.ndarray:
    """(…, 3) camera-frame points with z > 0 -> (…, 2) pixel coordinates (u, v)."""
    p = pts_cam @ K.T
    return p[..., :2] / p[..., 2:3]


def _to_fix(uv: np.ndarray) -> np.ndarray:
    """Pixel coordinates -> int32 fixed point for ``cv2.fillPoly(..., shift=_SHIFT)``."""
    return np.round(uv * _SCALE).astype(np.int32)


def box_corners(cuboids: Cuboids) -> np.ndarray:
    """(M, 8, 3) global corners in the devkit's order (x along the length l, y along the width w)."""
    lwh = cuboids.wlh[:, [1, 0, 2]] * 0.5
    local = _CORNER_SIGNS[None] * lwh[:, None, :]
    c, s = np.cos(cuboids.yaw), np.sin(cuboids.yaw)
    x = c[:, None] * local[..., 0] - s[:, None] * local[..., 1]
    y = s[:, None] * local[..., 0] + c[:, None] * local[..., 1]
    return np.stack([x, y, local[..., 2]], axis=-1) + cuboids.center[:, None, :]


def class_colour(category: str) -> tuple[int, int, int]:
    """The base RGB colour of a nuScenes category name."""
    for prefix, colour in CLASS_COLOURS:
        if category.startswith(prefix):
            return colour
    return DEFAULT_CLASS_COLOUR


# ---------------------------------------------------------------------------------------------------------------
# Rendering


class _Canvas:
    """The image being rendered plus its camera: rgb (H, W, 3) uint8, inverse depth (H, W) float32, index."""

    def __init__(self, K: np.ndarray, cam2global: np.ndarray, width: int, height: int, sky: np.ndarray):
        self.K = np.asarray(K, np.float64)
        self.K_inv = np.linalg.inv(self.K)
        T = np.asarray(cam2global, np.float64)
        self.R_gc = T[:3, :3].T  # global -> camera rotation
        self.t_gc = -self.R_gc @ T[:3, 3]
        self.cam_pos = T[:3, 3]
        self.W, self.H = int(width), int(height)
        self.rgb = sky.copy()
        self.inv_depth = np.zeros((self.H, self.W), np.float32)
        self.index = np.full((self.H, self.W), -1, np.int32)

    def to_cam(self, pts: np.ndarray) -> np.ndarray:
        """(…, 3) global -> camera frame."""
        return pts @ self.R_gc.T + self.t_gc

    def fill_ground(self, cam: np.ndarray, counts: np.ndarray, colour: tuple[int, int, int], near: float,
                    disjoint: bool) -> None:
        """Fill ground polygons given in camera coordinates, clipping those that cross the plane z = near.

        cam: (V, 3) vertices of all polygons, one after another; counts: (P,) vertices per polygon (>= 3).
        """
        if len(counts) == 0:
            return
        ends = np.cumsum(counts)
        starts = ends - counts
        zmin = np.minimum.reduceat(cam[:, 2], starts)
        zmax = np.maximum.reduceat(cam[:, 2], starts)
        front = zmin >= near
        straddle = np.flatnonzero((~front) & (zmax > near))
        p = cam @ self.K.T
        fix = _to_fix(p[:, :2] / np.maximum(p[:, 2:3], near))
        k = int(counts[0])
        if np.all(counts == k):
            polys = list(fix.reshape(-1, k, 2)[front])
        else:
            polys = [f for f, ok in zip(np.split(fix, ends[:-1]), front) if ok]
        for i in straddle:
            P = clip_polygon(cam[starts[i]:ends[i]], np.array([0.0, 0.0, 1.0]), -near)
            if len(P) >= 3:
                polys.append(_to_fix(_project(self.K, P)))
        if not polys:
            return
        if disjoint:
            cv2.fillPoly(self.rgb, polys, colour, lineType=cv2.LINE_8, shift=_SHIFT)
        else:
            for f in polys:
                cv2.fillPoly(self.rgb, [f], colour, lineType=cv2.LINE_8, shift=_SHIFT)

    def draw_face(self, P: np.ndarray, normal_cam: np.ndarray, colour: np.ndarray, edge_colour: np.ndarray,
                  index: int, near: float, edge_px: int) -> None:
        """Rasterise one planar face (k, 3 camera frame, outward ``normal_cam``) with a z-test on inverse depth.

        Over a plane n . X = d, 1/z = (n . K^-1 [u, v, 1]) / d is affine in (u, v): exact per-pixel depth.
        """
        if P[:, 2].min() < near:
            P = clip_polygon(P, np.array([0.0, 0.0, 1.0]), -near)
            if len(P) < 3:
                return
        uv = _project(self.K, P)
        x0 = max(int(np.floor(uv[:, 0].min())), 0)
        x1 = min(int(np.ceil(uv[:, 0].max())) + 1, self.W)
        y0 = max(int(np.floor(uv[:, 1].min())), 0)
        y1 = min(int(np.ceil(uv[:, 1].max())) + 1, self.H)
        if x0 >= x1 or y0 >= y1:
            return
        d = float(normal_cam @ P.mean(axis=0))
        if abs(d) < 1e-9:  # seen edge-on
            return
        a, b, c = (normal_cam @ self.K_inv) / d
        fix = _to_fix(uv - np.array([x0, y0], np.float64))
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.fillPoly(mask, [fix], 255, lineType=cv2.LINE_8, shift=_SHIFT)
        u = np.arange(x0, x1, dtype=np.float32) * np.float32(a)
        v = np.arange(y0, y1, dtype=np.float32) * np.float32(b) + np.float32(c)
        inv = v[:, None] + u[None, :]
        zroi = self.inv_depth[y0:y1, x0:x1]
        win = cv2.bitwise_and(cv2.compare(inv, zroi, cv2.CMP_GT), mask)  # 255 where this face is nearest
        if cv2.countNonZero(win) == 0:
            return
        # cv2 ops with dst = a view of the full buffers write in place (masked), far faster than numpy copyto
        cv2.copyTo(inv, win, zroi)
        _set_masked(self.index[y0:y1, x0:x1], win, (float(index), 0.0, 0.0, 0.0))
        rgb = self.rgb[y0:y1, x0:x1]
        _set_masked(rgb, win, tuple(float(x) for x in colour) + (0.0,))
        if edge_px > 0:
            edge = np.zeros_like(mask)
            cv2.polylines(edge, [fix], True, 255, thickness=edge_px, lineType=cv2.LINE_8, shift=_SHIFT)
            _set_masked(rgb, cv2.bitwise_and(edge, win), tuple(float(x) for x in edge_colour) + (0.0,))


def _set_masked(dst: np.ndarray, mask: np.ndarray, value: tuple) -> None:
    """dst[mask != 0] = value, in place (dst may be a view of a larger image). Windows of up to 4 pixels are set in
    numpy: beside a 4 x 1 window OpenCV reads the 4-tuple as a 4 x 1 array (an error, or other values)."""
    if dst.shape[0] * dst.shape[1] <= 4:
        fill = np.asarray(value[:dst.shape[2] if dst.ndim == 3 else 1], np.float64)
        if dst.dtype.kind in "iu":  # as cv2.add does: round half to even, saturate
            fill = np.clip(np.rint(fill), np.iinfo(dst.dtype).min, np.iinfo(dst.dtype).max)
        dst[mask != 0] = fill.astype(dst.dtype) if dst.ndim == 3 else fill.astype(dst.dtype)[0]
        return
    cv2.bitwise_and(dst, 0, dst=dst, mask=mask)
    cv2.add(dst, value, dst=dst, mask=mask)


def _draw_ground(canvas: _Canvas, ground: PreparedGround, max_ground_distance: float, near: float) -> None:
    """The infinite base ground, then every prepared layer in order (culled by distance to the camera)."""
    cx, cy = canvas.cam_pos[:2]
    big = 3000.0
    base = np.array([[cx - big, cy - big, 0], [cx + big, cy - big, 0], [cx + big, cy + big, 0],
                     [cx - big, cy + big, 0]], np.float64)
    canvas.fill_ground(canvas.to_cam(base), np.array([4]), GROUND_COLOURS["base"], near, disjoint=True)
    for layer in ground.layers:
        if len(layer) == 0:
            continue
        dist = np.linalg.norm(layer.centre - canvas.cam_pos[:2], axis=1) - layer.radius
        keep = np.flatnonzero(dist < max_ground_distance)
        if keep.size == 0:
            continue
        a, b = layer.starts[keep], layer.starts[keep + 1]
        counts = b - a
        idx = expand_ranges(a, counts)[1]
        v2 = layer.verts[idx]
        cam = canvas.to_cam(np.concatenate([v2, np.zeros((len(v2), 1))], axis=1))
        canvas.fill_ground(cam, counts, layer.colour, near, layer.disjoint)


def _shadow_polygons(corners: np.ndarray) -> list[np.ndarray]:
    """Ground shadows (z = 0) of boxes under LIGHT_DIR: convex hull of the projected corners, (k, 3) each."""
    flat = corners[..., :2] - corners[..., 2:3] / LIGHT_DIR[2] * LIGHT_DIR[None, None, :2]
    out = []
    for pts in flat:
        hull = cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2).astype(np.float64)
        out.append(np.concatenate([hull, np.zeros((len(hull), 1))], axis=1))
    return out


def _object_colours(cuboids: Cuboids) -> np.ndarray:
    """(M, 3) float base colours: class colour times a stable per-instance brightness jitter (0.88..1.12)."""
    base = np.array([class_colour(c) for c in cuboids.category], np.float64).reshape(-1, 3)
    ids = np.asarray(cuboids.ids, np.int64).reshape(-1)
    jitter = 0.88 + 0.24 * (((ids * 2654435761) % 1000003) / 1000003.0)
    return base * jitter[:, None]


def _draw_boxes(canvas: _Canvas, cuboids: Cuboids, corners: np.ndarray, near: float, max_distance: float,
                edge_px: int) -> None:
    """Every cuboid within ``max_distance`` of the camera: front-facing faces, shaded, z-tested."""
    if len(cuboids) == 0:
        return
    cam = canvas.to_cam(corners)  # (M, 8, 3)
    dist = np.linalg.norm(cuboids.center - canvas.cam_pos, axis=1)
    visible_box = (dist < max_distance) & (cam[..., 2].max(axis=1) > near)
    c, s = np.cos(cuboids.yaw), np.sin(cuboids.yaw)
    Rz = np.zeros((len(cuboids), 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
    normals_g = np.einsum("mij,fj->mfi", Rz, _FACE_NORMALS)  # (M, 6, 3)
    face_ctr_g = corners[:, _FACES].mean(axis=2)  # (M, 6, 3)
    facing = np.einsum("mfi,mfi->mf", normals_g, face_ctr_g - canvas.cam_pos) < 0
    shade = 0.55 + 0.45 * (0.5 + 0.5 * (normals_g @ LIGHT_DIR))  # half-Lambert with ambient (M, 6)
    base = _object_colours(cuboids)
    normals_c = normals_g @ canvas.R_gc.T
    for k in np.flatnonzero(visible_box):
        for f in np.flatnonzero(facing[k]):
            col = base[k]
            if f == _FRONT:
                col = 0.6 * col + 0.4 * 255.0
            elif f == _BACK:
                col = 0.7 * col + 0.3 * np.array([170.0, 20.0, 20.0])
            col = np.clip(col * shade[k, f], 0, 255)
            canvas.draw_face(cam[k, _FACES[f]], normals_c[k, f], col, 0.45 * col, int(k), near, edge_px)


def image_draws(rng: np.random.Generator, exposure_jitter: float = 0.05) -> tuple[float, int, int]:
    """The random numbers of one rendered image: exposure gain (1 +- exposure_jitter) and the offset (row, column,
    0..63 pixels) of its sensor-noise window. A writer that skips an image draws them all the same, so that every
    later draw from `rng` is the same with and without images."""
    gain = 1.0 + (float(rng.uniform(-exposure_jitter, exposure_jitter)) if exposure_jitter > 0 else 0.0)
    oy, ox = (int(o) for o in rng.integers(0, 64, size=2))
    return gain, oy, ox


def render_camera(
    ground: PreparedGround | MapLayers,
    cuboids: Cuboids | None,
    K: np.ndarray,
    cam2global: np.ndarray,
    width: int = 1600,
    height: int = 900,
    rng: np.random.Generator | None = None,
    *,
    max_distance: float = 80.0,
    max_ground_distance: float = 120.0,
    near: float = 0.1,
    shadows: bool = True,
    edge_px: int = 1,
    noise_std: float = 3.0,
    exposure_jitter: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
    """Render one camera image of the world.

    ground: the city (``prepare_ground(layers)`` once per city; a raw ``MapLayers`` is prepared on the fly, slow).
    cuboids: objects in the global frame (or None). K: (3, 3) intrinsics, pixels. cam2global: (4, 4) camera ->
    global (camera frame x right, y down, z forward). width, height: image size, pixels.
    rng: drives the noise and the exposure only (geometry is deterministic); None -> ``default_rng(0)``.
    max_distance: objects whose centre is farther from the camera (metres) are not drawn;
    max_ground_distance: ground polygons whose bounding circle is farther are culled. near: near plane, metres.
    noise_std: sensor noise, grey levels (0 = off); exposure_jitter: relative brightness gain range (0 = off).

    Returns rgb (H, W, 3) uint8 and instance_index (H, W) int32: the index into ``cuboids`` of the object painted
    at each pixel, -1 where none is.
    """
    if isinstance(ground, MapLayers):
        ground = prepare_ground(ground)
    rng = np.random.default_rng(0) if rng is None else rng
    cuboids = Cuboids.empty() if cuboids is None else cuboids
    canvas = _Canvas(K, cam2global, width, height, ground.background(width, height))
    ground_near = max(near, 0.5)  # the ground is >= ~1 m below the camera: a far near plane keeps ints small
    _draw_ground(canvas, ground, max_ground_distance, ground_near)
    corners = box_corners(cuboids) if len(cuboids) else np.zeros((0, 8, 3))
    if shadows and len(cuboids):
        near_boxes = np.linalg.norm(cuboids.center[:, :2] - canvas.cam_pos[:2], axis=1) < max_distance
        polys = _shadow_polygons(corners[near_boxes])
        if polys:
            counts = np.array([len(q) for q in polys])
            cam = canvas.to_cam(np.concatenate(polys))
            canvas.fill_ground(cam, counts, GROUND_COLOURS["shadows"], ground_near, disjoint=False)
    _draw_boxes(canvas, cuboids, corners, near, max_distance, edge_px)
    rgb = canvas.rgb
    gain, oy, ox = image_draws(rng, exposure_jitter)
    if noise_std > 0:
        tile = ground.noise_tile(width, height, noise_std)[oy:oy + height, ox:ox + width]
        rgb = cv2.add(rgb, tile, dtype=cv2.CV_8U)
    if gain != 1.0:
        rgb = cv2.convertScaleAbs(rgb, alpha=gain)
    return np.ascontiguousarray(rgb), canvas.index
