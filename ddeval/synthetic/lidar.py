"""Spinning-lidar simulator (LIDAR_TOP-like, Velodyne HDL-32E geometry) for the synthetic nuScenes-format dataset.

Rays are cast exactly against the ground plane z = 0 of the global frame and against the annotated cuboids
(ray / oriented-box slab test, the nearest hit wins).  Points come back in the LIDAR frame (nuScenes LIDAR_TOP:
x right, y forward, z up), as ``range * unit_direction`` along each beam, so the frame change is exact.

Point counts are consistent with the nuScenes devkit by construction: every object return is moved
``inside_margin`` metres (2 cm) inside its box along the ray, and range noise is clipped so that it never leaves
the box; finally every point is checked against every box it could lie in (the devkit's ``points_in_box`` test,
with a 1 mm safety margin) and the few ambiguous ones (inside two overlapping boxes, or a ground return grazing
a box) are dropped.  Hence, for the returned points,

    np.bincount(hit_index[hit_index >= 0], minlength=M)[i]
        == points_in_box(box_i_in_lidar_frame, points[:, :3].T).sum()      (nuScenes devkit)

for every box i; :func:`count_points_in_boxes` computes the right-hand side (vectorised, same test).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ddeval.synthetic.primitives import Cuboids

#: HDL-32E beam elevations (degrees), lowest first; the ring index of a point is its position in this array.
HDL32E_ELEVATIONS_DEG = np.linspace(-30.67, 10.67, 32)

#: Base reflectivity (0..255) by nuScenes category prefix; the ground (asphalt) uses GROUND_INTENSITY.
CLASS_INTENSITY = (
    ("vehicle.car", 45.0),
    ("vehicle.truck", 40.0),
    ("vehicle.bus", 40.0),
    ("vehicle.trailer", 35.0),
    ("vehicle.construction", 50.0),
    ("vehicle.motorcycle", 35.0),
    ("vehicle.bicycle", 30.0),
    ("human.pedestrian", 20.0),
    ("movable_object.barrier", 70.0),
    ("movable_object.trafficcone", 110.0),  # retro-reflective sleeve
)
DEFAULT_INTENSITY = 30.0
#: Elevations (degrees) of the visibility panorama: the cameras' vertical field of view (about +-20 deg), 0.5 deg apart.
VISIBILITY_ELEVATIONS_DEG = np.arange(-20.0, 20.001, 0.5)
GROUND_INTENSITY = 8.0


def beam_directions(n_azimuth: int = 1000, elevations_deg: np.ndarray = HDL32E_ELEVATIONS_DEG,
                    phase: float = 0.0) -> np.ndarray:
    """Unit ray directions in the lidar frame, (n_rings, n_azimuth, 3).

    Azimuth j is ``phase + 2 pi j / n_azimuth`` radians, measured in the lidar x-y plane from +x towards +y.
    """
    el = np.deg2rad(np.asarray(elevations_deg, np.float64))[:, None]
    az = phase + 2.0 * np.pi * np.arange(n_azimuth)[None, :] / n_azimuth
    return np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), axis=-1)


def _rz(yaw: np.ndarray) -> np.ndarray:
    """(M,) yaw -> (M, 3, 3) rotations about +z."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((len(yaw), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


def boxes_in_frame(cuboids: Cuboids, frame2global: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cuboids (global) -> centres (M, 3), half sizes along the box axes [l/2, w/2, h/2] (M, 3) and
    box -> frame rotations (M, 3, 3) in the frame whose pose is ``frame2global`` (4, 4)."""
    R = np.asarray(frame2global, np.float64)[:3, :3]
    t = np.asarray(frame2global, np.float64)[:3, 3]
    centre = (np.asarray(cuboids.center, np.float64) - t) @ R
    rot = np.einsum("ji,mjk->mik", R, _rz(np.asarray(cuboids.yaw, np.float64)))
    half = 0.5 * np.asarray(cuboids.wlh, np.float64)[:, [1, 0, 2]]
    return centre, half, rot


def points_in_boxes(points: np.ndarray, centre: np.ndarray, half: np.ndarray, rot: np.ndarray,
                    margin: float = 0.0) -> np.ndarray:
    """Which points lie inside which oriented boxes (the devkit's ``points_in_box`` test, all boxes at once).

    points: (N, 3); centre: (M, 3); half: (M, 3) half extents along the box axes; rot: (M, 3, 3) box -> frame.
    margin: metres added to every half extent (negative shrinks). Returns (N, M) bool; boundary points count as
    inside, as in the devkit.
    """
    p = np.asarray(points, np.float64)[:, :3]
    local = np.einsum("nmi,mij->nmj", p[:, None, :] - centre[None], rot)  # (N, M, 3) box-frame coordinates
    return np.all(np.abs(local) <= (half + margin)[None], axis=-1)


def count_points_in_boxes(points: np.ndarray, cuboids: Cuboids, lidar2global: np.ndarray) -> np.ndarray:
    """nuScenes ``num_lidar_pts``: points (N, >=3, lidar frame) inside each cuboid (global), (M,) int64.

    One pass per box over a cheap bounding-square pre-filter, then the exact test on the survivors.
    """
    if len(cuboids) == 0:
        return np.zeros(0, np.int64)
    centre, half, rot = boxes_in_frame(cuboids, lidar2global)
    pts = np.asarray(points)[:, :3].astype(np.float64)
    radius = np.linalg.norm(half, axis=1) + 1e-6
    counts = np.zeros(len(cuboids), np.int64)
    for k in range(len(cuboids)):
        sel = np.flatnonzero((np.abs(pts[:, 0] - centre[k, 0]) <= radius[k])
                             & (np.abs(pts[:, 1] - centre[k, 1]) <= radius[k]))
        if sel.size:
            local = np.abs((pts[sel] - centre[k]) @ rot[k])
            counts[k] = int(np.all(local <= half[k], axis=1).sum())
    return counts


def _class_intensity(categories) -> np.ndarray:
    out = []
    for cat in categories:
        out.append(next((v for prefix, v in CLASS_INTENSITY if cat.startswith(prefix)), DEFAULT_INTENSITY))
    return np.array(out, np.float64)


_CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)


def _candidate_rays(centre_l: np.ndarray, half: np.ndarray, rot_l: np.ndarray, el: np.ndarray,
                    n_azimuth: int, phase: float, max_range: float) -> np.ndarray | None:
    """Ray ids (ring * n_azimuth + azimuth index) that may hit one box; None when the box is out of range.

    Conservative angular window of the box seen from the lidar origin: azimuth from the bounding circle of its
    footprint, elevation from its z range and the range of horizontal distances (all in the lidar frame).
    """
    corners = centre_l + (_CORNER_SIGNS * half) @ rot_l.T  # (8, 3)
    dist = float(np.hypot(centre_l[0], centre_l[1]))
    rad = float(np.max(np.hypot(corners[:, 0] - centre_l[0], corners[:, 1] - centre_l[1])))
    if dist - rad > max_range:
        return None
    step = 2.0 * np.pi / n_azimuth
    if dist <= rad * 1.0001:
        az_idx = np.arange(n_azimuth)
    else:
        phi = np.arctan2(centre_l[1], centre_l[0])
        half_ang = np.arcsin(min(rad / dist, 1.0))
        lo = int(np.floor((phi - half_ang - phase) / step)) - 1
        hi = int(np.ceil((phi + half_ang - phase) / step)) + 1
        az_idx = np.arange(lo, hi + 1) % n_azimuth
    r_min, r_max = max(dist - rad, 1e-6), dist + rad
    z_lo, z_hi = corners[:, 2].min(), corners[:, 2].max()
    el_hi = np.arctan2(z_hi, r_min if z_hi > 0 else r_max)
    el_lo = np.arctan2(z_lo, r_max if z_lo > 0 else r_min)
    tol = 1e-3
    rings = np.flatnonzero((el >= el_lo - tol) & (el <= el_hi + tol))
    if rings.size == 0 or az_idx.size == 0:
        return None
    return (rings[:, None] * n_azimuth + az_idx[None, :]).ravel()


def _slab(o_b: np.ndarray, d_b: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray / axis-aligned box intersection (slab method) in the box frame.

    o_b: (3,) ray origin; d_b: (R, 3) directions; half: (3,). Returns t_in (R,), t_out (R,) and the axis (R,)
    whose slab is entered last (the face hit). A ray misses when t_in > t_out.
    """
    d = np.where(np.abs(d_b) < 1e-12, 1e-12, d_b)
    inv = 1.0 / d
    t1 = (-half - o_b) * inv
    t2 = (half - o_b) * inv
    tn = np.minimum(t1, t2)
    tf = np.maximum(t1, t2)
    axis = np.argmax(tn, axis=1)
    return tn.max(axis=1), tf.min(axis=1), axis


@dataclass
class BoxTrace:
    """Rays (R,) traced against boxes (M,): per ray the entry / exit distance of the nearest box it meets (inf if
    none), that box (-1 if none) and |cos| of its incidence on the face hit; per box its candidate ray ids (None
    when out of range) and `footprint`, how many rays meet it (whether or not a nearer box hides it)."""

    t_in: np.ndarray
    t_out: np.ndarray
    box: np.ndarray
    face_cos: np.ndarray
    candidates: list
    footprint: np.ndarray


def _trace_boxes(cuboids: Cuboids, sensor2global: np.ndarray, d_g: np.ndarray, el: np.ndarray, n_azimuth: int,
                 phase: float, max_range: float) -> BoxTrace:
    """Exact slab test of every box against its candidate rays; d_g (R, 3) unit ray directions (global frame) of
    the (ring, azimuth) grid of `beam_directions(n_azimuth, el, phase)`; the sensor frame is z-up."""
    n_rays, M = len(d_g), len(cuboids)
    origin = np.asarray(sensor2global, np.float64)[:3, 3]
    trace = BoxTrace(np.full(n_rays, np.inf), np.full(n_rays, np.inf), np.full(n_rays, -1, np.int64),
                     np.ones(n_rays), [None] * M, np.zeros(M, np.int64))
    if M == 0:
        return trace
    centre_l, half, rot_l = boxes_in_frame(cuboids, sensor2global)
    Rz = _rz(np.asarray(cuboids.yaw, np.float64))
    for k in range(M):
        ids = _candidate_rays(centre_l[k], half[k], rot_l[k], el, n_azimuth, phase, max_range)
        if ids is None:
            continue
        trace.candidates[k] = ids
        o_b = (origin - cuboids.center[k]) @ Rz[k]
        if np.all(np.abs(o_b) <= half[k]):  # the sensor is inside this box: it cannot see it
            continue
        d_b = d_g[ids] @ Rz[k]
        t_in, t_out, axis = _slab(o_b, d_b, half[k])
        meets = (t_in <= t_out) & (t_in > 0)
        trace.footprint[k] = int(meets.sum())
        hit = meets & (t_in < trace.t_in[ids])
        ids_h = ids[hit]
        trace.t_in[ids_h], trace.t_out[ids_h], trace.box[ids_h] = t_in[hit], t_out[hit], k
        trace.face_cos[ids_h] = np.abs(d_b[hit, axis[hit]])
    return trace


def visible_fractions(cuboids: Cuboids, eye2global: np.ndarray, *, az_step_deg: float = 0.5,
                      elevations_deg: np.ndarray = VISIBILITY_ELEVATIONS_DEG, max_range: float = 80.0) -> np.ndarray:
    """Visible share (M,) of each box's angular footprint seen from an eye: the rays of a panorama (every
    `az_step_deg` in azimuth, at `elevations_deg`) that meet the box, and of those, the ones that meet no nearer box.

    eye2global: (4, 4) pose of the eye (its frame z-up; azimuth measured in its x-y plane). Boxes out of
    `max_range` (metres) or met by no ray get 0. The ground hides nothing (boxes stand on it).
    """
    if len(cuboids) == 0:
        return np.zeros(0)
    n_azimuth = int(round(360.0 / az_step_deg))
    el = np.deg2rad(np.asarray(elevations_deg, np.float64))
    d_g = beam_directions(n_azimuth, elevations_deg).reshape(-1, 3) @ np.asarray(eye2global, np.float64)[:3, :3].T
    trace = _trace_boxes(cuboids, eye2global, d_g, el, n_azimuth, 0.0, max_range)
    seen = np.bincount(trace.box[trace.box >= 0], minlength=len(cuboids))
    return np.where(trace.footprint > 0, seen / np.maximum(trace.footprint, 1), 0.0)


def cast_lidar(
    cuboids: Cuboids | None,
    lidar2global: np.ndarray,
    rng: np.random.Generator,
    *,
    n_azimuth: int = 1000,
    elevations_deg: np.ndarray = HDL32E_ELEVATIONS_DEG,
    max_range: float = 70.0,
    min_range: float = 1.0,
    range_noise_std: float = 0.01,
    dropout: float = 0.02,
    inside_margin: float = 0.02,
    random_phase: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """One full revolution of a spinning lidar against the ground plane z = 0 and the cuboids.

    cuboids: objects in the global frame (or None); lidar2global: (4, 4) lidar -> global pose (the lidar frame is
    x right, y forward, z up). rng: drives the azimuth phase, the range noise, the dropout and intensity noise.
    n_azimuth: azimuth steps per revolution; elevations_deg: beam elevations (ring index = position);
    max_range / min_range: metres; range_noise_std: metres, along the ray; dropout: fraction of returns lost;
    inside_margin: object returns are placed at least this far (metres, along the ray) inside their box.

    Returns points (N, 5) float32 in the LIDAR frame, columns [x, y, z, intensity (0..255), ring index], and
    hit_index (N,) int64: index into ``cuboids`` of the object hit, -1 for the ground. Points are ordered by
    ring, then azimuth. See the module docstring for the devkit ``points_in_box`` guarantee.
    """
    cuboids = Cuboids.empty() if cuboids is None else cuboids
    T = np.asarray(lidar2global, np.float64)
    R, origin = T[:3, :3], T[:3, 3]
    el = np.deg2rad(np.asarray(elevations_deg, np.float64))
    phase = float(rng.uniform(0.0, 2.0 * np.pi / n_azimuth)) if random_phase else 0.0
    d_l = beam_directions(n_azimuth, elevations_deg, phase).reshape(-1, 3)  # (R, 3) lidar frame
    d_g = d_l @ R.T
    n_rays = len(d_l)

    # Ground plane.
    t_ground = np.full(n_rays, np.inf)
    down = d_g[:, 2] < -1e-9
    if origin[2] > 0:
        t_ground[down] = -origin[2] / d_g[down, 2]

    # Boxes: candidate rays per box, exact slab test, nearest entry per ray.
    M = len(cuboids)
    trace = _trace_boxes(cuboids, T, d_g, el, n_azimuth, phase, max_range)
    t_obj, t_exit, obj, face_cos, candidates = trace.t_in, trace.t_out, trace.box, trace.face_cos, trace.candidates

    is_obj = t_obj < t_ground
    t = np.where(is_obj, t_obj, t_ground)
    valid = (t >= min_range) & (t <= max_range)
    if dropout > 0:
        valid &= rng.random(n_rays) >= dropout
    ray = np.flatnonzero(valid)
    is_obj = is_obj[ray]
    noise = rng.normal(0.0, range_noise_std, len(ray)) if range_noise_std > 0 else np.zeros(len(ray))
    r = t[ray] + noise
    # Object returns: inside the box by inside_margin, noise clipped to stay inside.
    t_in, t_out = t_obj[ray[is_obj]], t_exit[ray[is_obj]]
    lo, hi = t_in + 0.5 * inside_margin, t_out - 0.5 * inside_margin
    inner = np.clip(t_in + inside_margin + noise[is_obj], lo, np.maximum(hi, lo))
    r[is_obj] = np.where(hi > lo, inner, 0.5 * (t_in + t_out))
    hit_index = np.where(is_obj, obj[ray], -1)

    pts = (r[:, None] * d_l[ray]).astype(np.float32)

    # Intensity: reflectivity x incidence, range fall-off, a little noise.
    base = np.full(len(ray), GROUND_INTENSITY)
    cos_inc = np.abs(d_g[ray, 2])
    if M:
        base[is_obj] = _class_intensity(cuboids.category)[hit_index[is_obj]]
        cos_inc[is_obj] = face_cos[ray[is_obj]]
    intensity = base * (0.5 + 0.5 * cos_inc) * (1.0 - 0.3 * np.clip(r / max_range, 0, 1))
    intensity = np.clip(intensity + rng.normal(0.0, 2.0, len(ray)), 0.0, 255.0)
    ring = (ray // n_azimuth).astype(np.float32)

    keep = _consistent(pts, hit_index, ray, candidates, cuboids, T, n_rays)
    points = np.stack([pts[:, 0], pts[:, 1], pts[:, 2], intensity.astype(np.float32), ring], axis=1)
    return points[keep].astype(np.float32), hit_index[keep].astype(np.int64)


def _consistent(pts: np.ndarray, hit_index: np.ndarray, ray: np.ndarray, candidates, cuboids: Cuboids,
                lidar2global: np.ndarray, n_rays: int, eps: float = 1e-3) -> np.ndarray:
    """Keep-mask (N,) of points whose box membership is unambiguous under the devkit test.

    An object point must be inside its own box shrunk by ``eps`` and outside every other box grown by ``eps``;
    a ground point must be outside every box grown by ``eps``. Only points on a box's candidate rays can lie in
    it (a point lies on its ray), so each box is tested against those points only. pts: (N, 3) float32, lidar.
    """
    keep = np.ones(len(pts), bool)
    if len(cuboids) == 0 or len(pts) == 0:
        return keep
    centre, half, rot = boxes_in_frame(cuboids, lidar2global)
    point_of_ray = np.full(n_rays, -1, np.int64)
    point_of_ray[ray] = np.arange(len(ray))
    p64 = pts[:, :3].astype(np.float64)
    for k, ids in enumerate(candidates):
        if ids is None:
            continue
        idx = point_of_ray[ids]
        idx = idx[idx >= 0]
        if idx.size == 0:
            continue
        local = np.abs((p64[idx] - centre[k]) @ rot[k])
        own = hit_index[idx] == k
        inside_strict = np.all(local <= half[k] - eps, axis=1)
        inside_loose = np.all(local <= half[k] + eps, axis=1)
        keep[idx[own & ~inside_strict]] = False
        keep[idx[~own & inside_loose]] = False
    return keep
