"""Vector-map ground truth of one sample: the ``map_annos`` of SparseDrive's info records, built fast.

For a LIDAR_TOP pose (global x, y and yaw of the sensor's +x axis) the map elements inside the region of interest
(ROI, lidar frame: x in [-15, 15] m lateral, y in [-30, 30] m longitudinal) are returned as raw polylines, float64
(n_i, 2), in the 2-D lidar frame (z, pitch and roll ignored), keyed by label in SparseDrive's insertion order:

* ``1`` divider: ``lane_divider`` and ``road_divider`` lines clipped to the ROI, split into their parts;
* ``0`` ped_crossing: ``ped_crossing`` polygons clipped to the ROI; polygons whose envelopes overlap and whose
  minimum-rotated-rectangle long sides are nearly parallel (1 - |cos| < 0.01) are merged; each exterior ring is
  oriented counter-clockwise and clipped to the ROI (usually a closed polyline);
* ``2`` boundary: the contour of the union of the clipped ``road_segment`` and ``lane`` polygons, exteriors
  clockwise (drivable area on the right), holes counter-clockwise, clipped to the ROI shrunk by 0.2 m.

Same semantics as SparseDrive's extractor on top of the devkit's ``NuScenesMapExplorer`` (spec/data.md §1.9), with
two differences in *how*, not *what*: (1) each location's geometry is built once (`LocationMap`) and an STRtree picks
the candidates of a patch, instead of rebuilding every record of the city for every sample; (2) the crossing merge
uses the integer indices that shapely >= 2 STRtree queries return (SparseDrive's id()-keyed lookup raises KeyError
on shapely 2). Clipping happens in global coordinates with the devkit's rotated patch and the result is moved into
the lidar frame with the devkit's rotate-then-translate arithmetic, so the vertices match the reference bit for bit
on ordinary inputs. Degenerate clip results (points, mixed collections) are reduced to their line / polygon parts.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import shapely
from shapely import affinity, ops
from shapely.geometry import LineString, Polygon, box
from shapely.geometry.base import BaseGeometry

from ddeval.errors import InputError

#: Map classes; the label of a class is its index (SparseDrive's MAP_CLASSES).
#: Labels in the insertion order of ``map_annos`` (divider, ped_crossing, boundary).
LABEL_ORDER: Tuple[int, ...] = (1, 0, 2)
#: ROI (x extent, y extent) in metres in the lidar frame (x right, y forward).
ROI_SIZE: Tuple[float, float] = (30.0, 60.0)
#: Boundaries are clipped to the ROI shrunk by this margin (m), so the ROI's own edges do not become boundaries.
BOUNDARY_MARGIN = 0.2
#: Two crossings are merged when 1 - |cos(angle between their long sides)| is below this (about 8 degrees).
PARALLEL_TOLERANCE = 0.01
#: The four nuScenes map locations.
LOCATIONS: Tuple[str, ...] = ("boston-seaport", "singapore-hollandvillage", "singapore-onenorth",
                              "singapore-queenstown")
LINE_LAYERS: Tuple[str, ...] = ("lane_divider", "road_divider")
POLYGON_LAYERS: Tuple[str, ...] = ("ped_crossing", "road_segment", "lane")

MapAnnos = Dict[int, List[np.ndarray]]


@dataclass(frozen=True)
class _Layer:
    """Geometries of one map layer in record order (global frame) and an STRtree over them."""

    geoms: np.ndarray  # object array of shapely geometries
    tree: shapely.STRtree


class LocationMap:
    """The layers of one location's map expansion that the map GT needs, built once.

    Use :meth:`from_expansion` to read ``<dataroot>/maps/expansion/<location>.json``, then :meth:`annos` per sample.
    """

    def __init__(self, location: str, layers: Dict[str, _Layer], roi_size: Tuple[float, float] = ROI_SIZE):
        self.location = location
        self.layers = layers
        self.roi_size = (float(roi_size[0]), float(roi_size[1]))
        half_x, half_y = self.roi_size[0] / 2, self.roi_size[1] / 2
        self._roi = box(-half_x, -half_y, half_x, half_y)
        m = BOUNDARY_MARGIN
        self._boundary_roi = box(-half_x + m, -half_y + m, half_x - m, half_y - m)

    def with_roi(self, roi_size: Tuple[float, float]) -> "LocationMap":
        """The same layers (shared, nothing rebuilt) with another ROI (x extent, y extent) in metres."""
        return LocationMap(self.location, self.layers, roi_size)

    @classmethod
    def from_expansion(cls, dataroot: str, location: str, roi_size: Tuple[float, float] = ROI_SIZE) -> "LocationMap":
        """Read the map expansion JSON of ``location`` and build its layers (global frame, metres)."""
        path = os.path.join(dataroot, "maps", "expansion", f"{location}.json")
        try:
            with open(path, "r") as f:
                data = json.load(f)
            return cls.from_json(data, location, roi_size)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise InputError(f"map expansion {path}", "a nuScenes map-expansion v1.3 JSON (node, line, polygon, "
                             f"{', '.join(LINE_LAYERS + POLYGON_LAYERS)} layers)", f"{type(exc).__name__}: {exc}",
                             "re-download nuScenes-map-expansion-v1.3 into <dataroot>/maps/") from None

    @classmethod
    def from_json(cls, data: dict, location: str, roi_size: Tuple[float, float] = ROI_SIZE) -> "LocationMap":
        """Build from an already parsed map expansion dict (same content as the JSON file)."""
        nodes = {n["token"]: (float(n["x"]), float(n["y"])) for n in data["node"]}
        lines = {r["token"]: r["node_tokens"] for r in data["line"]}
        polygons = {r["token"]: r for r in data["polygon"]}
        layers: Dict[str, _Layer] = {}
        for name in LINE_LAYERS:
            geoms = []
            for rec in data[name]:
                coords = [nodes[t] for t in lines[rec["line_token"]]]
                if len(coords) >= 2:  # the devkit skips lines without nodes
                    geoms.append(LineString(coords))
            layers[name] = _make_layer(geoms)
        for name in POLYGON_LAYERS:
            geoms = []
            for rec in data[name]:
                poly = _polygon(polygons[rec["polygon_token"]], nodes)
                if poly.is_valid:  # the devkit skips invalid polygons of these layers
                    geoms.append(poly)
            layers[name] = _make_layer(geoms)
        return cls(location, layers, roi_size)

    # ------------------------------------------------------------------------------------------------ per sample
    def patch(self, x: float, y: float, yaw_deg: float) -> Polygon:
        """The ROI as a global-frame polygon: an axis-aligned box about (x, y) rotated by ``yaw_deg`` (as the
        devkit's ``get_patch_coord`` with patch_box (x, y, roi_y, roi_x))."""
        half_x, half_y = self.roi_size[0] / 2.0, self.roi_size[1] / 2.0
        patch = box(x - half_x, y - half_y, x + half_x, y + half_y)
        return affinity.rotate(patch, yaw_deg, origin=(x, y), use_radians=False)

    def clipped(self, layer: str, patch: Polygon, x: float, y: float, yaw_deg: float) -> List[BaseGeometry]:
        """Records of ``layer`` intersected with ``patch`` (record order), moved into the 2-D lidar frame."""
        lay = self.layers[layer]
        if len(lay.geoms) == 0:
            return []
        idx = np.sort(lay.tree.query(patch))
        if len(idx) == 0:
            return []
        parts = shapely.intersection(lay.geoms[idx], patch)
        parts = parts[~shapely.is_empty(parts)]
        if len(parts) == 0:
            return []
        return list(to_patch_frame(parts, x, y, yaw_deg))

    def annos(self, x: float, y: float, yaw: float) -> MapAnnos:
        """``map_annos`` for a LIDAR_TOP pose: global position (x, y) metres and heading ``yaw`` (radians) of the
        lidar's +x axis. Returns {1: dividers, 0: ped crossings, 2: boundaries}, lists of float64 (n, 2) arrays in
        the lidar frame (metres)."""
        yaw_deg = yaw / np.pi * 180
        patch = self.patch(x, y, yaw_deg)
        dividers = _line_parts(self.clipped("lane_divider", patch, x, y, yaw_deg)
                               + self.clipped("road_divider", patch, x, y, yaw_deg))
        crossings = merge_crossings(_polygon_parts(self.clipped("ped_crossing", patch, x, y, yaw_deg)))
        contours = [c for c in crossing_contours(crossings, self._roi) if c is not None]
        boundaries = self.boundary_lines(patch, x, y, yaw_deg)
        return {1: [_coords(g) for g in dividers], 0: [_coords(g) for g in contours],
                2: [_coords(g) for g in boundaries]}

    def boundary_lines(self, patch: Polygon, x: float, y: float, yaw_deg: float) -> List[LineString]:
        """Road boundaries of ``patch`` (:meth:`patch` of the same pose) in the patch frame: the contour of the union
        of the clipped ``road_segment`` and ``lane`` polygons, clipped to the ROI shrunk by ``BOUNDARY_MARGIN``
        (see :func:`drivable_contours`)."""
        roads = ops.unary_union(self.clipped("road_segment", patch, x, y, yaw_deg))
        lanes = ops.unary_union(self.clipped("lane", patch, x, y, yaw_deg))
        drivable = _polygon_parts([ops.unary_union([roads, lanes])])
        return drivable_contours(drivable, self._boundary_roi)

    def has_dividers_or_crossings(self, patch: Polygon, x: float, y: float, yaw_deg: float) -> bool:
        """Whether any ``lane_divider`` / ``road_divider`` line or ``ped_crossing`` polygon overlaps ``patch``."""
        for layer in LINE_LAYERS:
            if _line_parts(self.clipped(layer, patch, x, y, yaw_deg)):
                return True
        return bool(_polygon_parts(self.clipped("ped_crossing", patch, x, y, yaw_deg)))


def lidar_map_pose(lidar2ego_translation: Sequence[float], lidar2ego_rotation: Sequence[float],
                   ego2global_translation: Sequence[float], ego2global_rotation: Sequence[float]
                   ) -> Tuple[float, float, float]:
    """Global (x, y) in metres and heading (radians) of the LIDAR_TOP +x axis, for :meth:`LocationMap.annos`.

    Computed along SparseDrive's numerical route (pyquaternion matrices, lidar->global product, quaternion from that
    matrix, the devkit's ``quaternion_yaw``): clipping at the ROI edges is sensitive to the last bits of the pose
    (an edge lying exactly on the ROI border stays in or drops out), so the same route gives the same polylines.
    """
    from pyquaternion import Quaternion

    l2e = np.eye(4)
    l2e[:3, :3] = Quaternion(lidar2ego_rotation).rotation_matrix
    l2e[:3, 3] = np.asarray(lidar2ego_translation, dtype=np.float64)
    e2g = np.eye(4)
    e2g[:3, :3] = Quaternion(ego2global_rotation).rotation_matrix
    e2g[:3, 3] = np.asarray(ego2global_translation, dtype=np.float64)
    l2g = e2g @ l2e
    heading = Quaternion(Quaternion(matrix=l2g).q).rotation_matrix @ np.array([1, 0, 0])
    return float(l2g[0, 3]), float(l2g[1, 3]), float(np.arctan2(heading[1], heading[0]))


# --------------------------------------------------------------------------------------------------- geometry ops
def to_patch_frame(geoms: np.ndarray, x: float, y: float, yaw_deg: float) -> np.ndarray:
    """Rotate geometries by -yaw_deg about (x, y), then translate by (-x, -y): global -> 2-D lidar frame.

    Vectorised over an object array of geometries; the arithmetic is that of shapely's ``affinity.rotate`` followed
    by ``affinity.affine_transform`` (as the devkit's explorer does), so results are identical.
    """
    angle = -yaw_deg * np.pi / 180.0
    cosp, sinp = np.cos(angle), np.sin(angle)
    cosp = 0.0 if abs(cosp) < 2.5e-16 else cosp
    sinp = 0.0 if abs(sinp) < 2.5e-16 else sinp
    xoff = x - x * cosp + y * sinp
    yoff = y - x * sinp - y * cosp
    a, b, d, e = cosp, -sinp, sinp, cosp

    def _move(coords: np.ndarray) -> np.ndarray:
        px, py = coords.T
        rx = a * px + b * py + xoff
        ry = d * px + e * py + yoff
        return np.stack([1.0 * rx + 0.0 * ry + (-x), 0.0 * rx + 1.0 * ry + (-y)]).T

    return shapely.transform(geoms, _move)


def merge_crossings(polygons: Sequence[Polygon]) -> List[Polygon]:
    """Merge ped-crossing pieces: each polygon (in order, unless already merged) absorbs every not-yet-used
    polygon whose envelope intersects its own and whose long side is within ~8 degrees of parallel to its own;
    the merged results are split into polygons again."""
    if len(polygons) == 0:
        return []
    polygons = list(polygons)
    tree = shapely.STRtree(polygons)
    directions = [_long_side(p) for p in polygons]
    remaining = np.ones(len(polygons), dtype=bool)
    merged: List[BaseGeometry] = []
    for i, poly in enumerate(polygons):
        if not remaining[i]:
            continue
        remaining[i] = False
        vec_i, len_i = directions[i]
        out = poly
        for j in tree.query(poly):
            if not remaining[j]:
                continue
            vec_j, len_j = directions[j]
            cos = vec_i.dot(vec_j) / (len_i * len_j)
            if 1 - np.abs(cos) < PARALLEL_TOLERANCE:
                out = out.union(polygons[j])
                remaining[j] = False
        merged.append(out)
    return _polygon_parts(merged)


def crossing_contour(polygon: Polygon, roi: Polygon) -> Optional[LineString]:
    """Counter-clockwise exterior ring of a crossing clipped to ``roi`` as one LineString (pieces are line-merged,
    and if still several, their vertices are chained in order); None if nothing is left."""
    return crossing_contours([polygon], roi)[0]


def crossing_contours(polygons: Sequence[Polygon], roi: Polygon) -> List[Optional[LineString]]:
    """:func:`crossing_contour` of each polygon; the orientation and the clip run as one vectorised call each (the
    same GEOS operations per ring, so the same results)."""
    if len(polygons) == 0:
        return []
    clipped = shapely.intersection(_oriented(shapely.get_exterior_ring(_object_array(polygons)), True), roi)
    return [_single_line(lines) for lines in clipped]


def _single_line(lines: BaseGeometry) -> Optional[LineString]:
    """A clipped ring as one LineString: as is, else its non-point pieces line-merged, else their vertices chained;
    None if nothing is left."""
    if lines.geom_type != "LineString":
        pieces = [g for g in shapely.get_parts(lines) if g.geom_type != "Point"]
        if not pieces:
            return None
        lines = ops.linemerge(pieces)
        if lines.geom_type != "LineString":
            lines = LineString(np.concatenate([np.asarray(g.coords) for g in lines.geoms], axis=0))
    return None if lines.is_empty else lines


def drivable_contours(polygons: Sequence[Polygon], roi: Polygon) -> List[LineString]:
    """Boundaries of drivable polygons: exteriors clockwise, holes counter-clockwise (drivable area on the right),
    each clipped to ``roi``, line-merged and split into LineStrings (exteriors first, then holes). Each step runs as
    one vectorised call over the rings (the same GEOS operation per ring as one call per ring)."""
    exteriors = shapely.get_exterior_ring(_object_array(polygons))
    holes = _object_array([ring for p in polygons for ring in p.interiors])
    out: List[LineString] = []
    for rings, want_ccw in ((exteriors, False), (holes, True)):
        if len(rings) == 0:
            continue
        lines = shapely.intersection(_oriented(rings, want_ccw), roi)
        multi = shapely.get_type_id(lines) == _MULTILINESTRING
        if multi.any():
            lines[multi] = shapely.line_merge(lines[multi])
        out.extend(_line_parts(lines))
    return out


def _oriented(rings: np.ndarray, want_ccw: bool) -> np.ndarray:
    """The rings (object array) with their vertex order reversed where their orientation is not the wanted one."""
    flip = shapely.is_ccw(rings) != want_ccw
    if flip.any():
        rings = rings.copy()
        rings[flip] = shapely.reverse(rings[flip])
    return rings


# -------------------------------------------------------------------------------------------------------- helpers
def _object_array(geoms: Sequence[BaseGeometry]) -> np.ndarray:
    """Geometries as a 1-D object array (for shapely's vectorised functions)."""
    arr = np.empty(len(geoms), dtype=object)
    arr[:] = list(geoms)
    return arr


def _make_layer(geoms: List[BaseGeometry]) -> _Layer:
    arr = _object_array(geoms)
    return _Layer(arr, shapely.STRtree(arr))


def _polygon(record: dict, nodes: Dict[str, Tuple[float, float]]) -> Polygon:
    """A map-expansion polygon record as a shapely Polygon (empty holes dropped, as the devkit does)."""
    exterior = [nodes[t] for t in record["exterior_node_tokens"]]
    holes = [[nodes[t] for t in h["node_tokens"]] for h in record.get("holes", [])]
    return Polygon(exterior, [h for h in holes if len(h) > 0])


_LINESTRING, _POLYGON, _MULTILINESTRING = 1, 3, 5  # shapely type ids


def _valid_parts(geoms: Sequence[BaseGeometry], type_id: int) -> List[BaseGeometry]:
    """Parts of (multi-part) geometries, in order, of one shapely type id, valid and non-empty (vectorised)."""
    if len(geoms) == 0:
        return []
    parts = shapely.get_parts(geoms if isinstance(geoms, np.ndarray) else _object_array(geoms))
    keep = (shapely.get_type_id(parts) == type_id) & shapely.is_valid(parts) & ~shapely.is_empty(parts)
    return list(parts[keep])


def _line_parts(geoms: Sequence[BaseGeometry]) -> List[LineString]:
    """Valid, non-empty LineStrings of (Multi)LineStrings / collections; points are dropped."""
    return _valid_parts(geoms, _LINESTRING)


def _polygon_parts(geoms: Sequence[BaseGeometry]) -> List[Polygon]:
    """Valid, non-empty Polygons of (Multi)Polygons / collections."""
    return _valid_parts(geoms, _POLYGON)


def _long_side(polygon: Polygon) -> Tuple[np.ndarray, float]:
    """The longer side of the polygon's minimum-area rotated rectangle (shapely's ``minimum_rotated_rectangle``):
    (vector (2,), length); the rectangle's first side when both are equally long.

    Rotating calipers over the convex-hull edges, vectorised. When several edges give (nearly) the same minimum area
    with *different* rectangles (e.g. every edge of a triangle), the choice depends on rounding, so the rectangle is
    then taken from shapely itself, keeping the result identical to SparseDrive's.
    """
    hull = np.asarray(polygon.convex_hull.exterior.coords)  # closed ring (P + 1, 2)
    edges = hull[1:] - hull[:-1]
    u = edges / np.sqrt(edges[:, 0] ** 2 + edges[:, 1] ** 2)[:, None]  # (E, 2) unit edge directions
    v = np.stack([-u[:, 1], u[:, 0]], axis=-1)
    along, across = hull @ u.T, hull @ v.T  # (P + 1, E)
    extent_u = along.max(axis=0) - along.min(axis=0)
    extent_v = across.max(axis=0) - across.min(axis=0)
    area = extent_u * extent_v
    longer_u = extent_u >= extent_v
    sides = np.where(longer_u[:, None], u * extent_u[:, None], v * extent_v[:, None])  # (E, 2)
    near = np.flatnonzero(area <= area.min() * (1 + 1e-9))
    first = sides[near[0]]
    n0 = np.linalg.norm(first)
    same = all(abs(abs(sides[j] @ first) / (np.linalg.norm(sides[j]) * n0) - 1) < 1e-12
               and abs(np.linalg.norm(sides[j]) - n0) < 1e-9 * n0 and
               abs(extent_u[j] - extent_v[j]) > 1e-9 * n0 for j in near)
    if not same:  # ambiguous: let shapely decide, as the reference does
        corners = np.asarray(polygon.minimum_rotated_rectangle.exterior.coords)[:3]
        pair = corners[1:] - corners[:-1]
        lengths = np.linalg.norm(pair, axis=-1)
        k = int(lengths.argmax())
        return pair[k], float(lengths[k])
    return first, float(n0)


def _coords(geom: BaseGeometry) -> np.ndarray:
    """Vertices of a LineString as float64 (n, 2)."""
    return np.asarray(geom.coords, dtype=np.float64)[:, :2]
