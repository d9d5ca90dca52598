"""A procedural city: a grid road network with lanes, intersections, crossings and sidewalks (global frame, metres).

The same geometry feeds the renderer (`MapLayers`), the traffic simulation (`LanePath` graph) and the
nuScenes map-expansion writer (`map_expansion.py`), so what is drawn is what the map says.

Layout: `nx` x `ny` intersections on a grid; every grid row carries an east-west road, every column a
north-south road. A road has `lanes` lanes per direction (3.5 m each); lane index 0 is next to the road divider.
Traffic keeps right (Boston) or left (Singapore).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np

from ddeval.synthetic.primitives import MapLayers

LANE_WIDTH = 3.5
SIDEWALK_WIDTH = 3.0
CROSSING_DEPTH = 4.0
INTERSECTION_MARGIN = 4.0  # metres of intersection box beyond the crossing road's curb
STOP_LINE_GAP = 1.0  # metres between the stop line and the crossing
STOP_LINE_WIDTH = 0.4

LOCATIONS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")
CITY_ORIGIN = {  # where the grid starts in each location's map frame; the map canvas starts at (0, 0)
    "singapore-onenorth": (160.0, 140.0),
    "singapore-hollandvillage": (140.0, 170.0),
    "singapore-queenstown": (180.0, 150.0),
    "boston-seaport": (150.0, 160.0),
}


@dataclass
class Road:
    """One straight stretch of road between two intersections, with both directions of travel.

    start, end: (2,) road centre line points at the intersection box edges; `lanes` per direction.
    """

    token: str
    start: np.ndarray
    end: np.ndarray
    lanes: int
    start_node: Tuple[int, int]
    end_node: Tuple[int, int]

    @property
    def direction(self) -> np.ndarray:
        d = self.end - self.start
        return d / np.linalg.norm(d)

    @property
    def left_normal(self) -> np.ndarray:
        d = self.direction
        return np.array([-d[1], d[0]])

    @property
    def half_width(self) -> float:
        return self.lanes * LANE_WIDTH

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.end - self.start))


@dataclass
class LanePath:
    """A drivable path: a lane along a road, or a connector through an intersection.

    points: (n, 2) centre line sampled densely (<= 1 m), in driving order. arc: (shape, radius, lengths)
    describing it as a three-piece arcline path (nuScenes `arcline_path_3`). For lanes, `road` and `lane_index`
    say where it lies; `direction` = +1 along the road's start->end, -1 against it.
    """

    token: str
    points: np.ndarray
    kind: str  # 'lane' or 'connector'
    start_pose: Tuple[float, float, float]
    end_pose: Tuple[float, float, float]
    arc: Tuple[str, float, Tuple[float, float, float]]
    road: Optional[str] = None
    lane_index: int = 0
    direction: int = 1
    intersection: Optional[Tuple[int, int]] = None
    turn: str = "straight"  # for connectors: 'straight', 'left' or 'right'
    outgoing: List[str] = field(default_factory=list)
    incoming: List[str] = field(default_factory=list)
    lanes_total: int = 1  # lanes of the road in this direction (for lane changes)


@dataclass
class Intersection:
    """A signalised grid intersection: centre, half extents of its box, the crossings and stop lines around it."""

    index: Tuple[int, int]
    center: np.ndarray
    half_x: float
    half_y: float
    crossings: Dict[str, np.ndarray] = field(default_factory=dict)  # approach ('N','S','E','W') -> (4, 2) polygon
    stop_lines: Dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def polygon(self) -> np.ndarray:
        cx, cy = self.center
        hx, hy = self.half_x, self.half_y
        return np.array([[cx - hx, cy - hy], [cx + hx, cy - hy], [cx + hx, cy + hy], [cx - hx, cy + hy]])


@dataclass
class City:
    """Everything about one location's road network."""

    location: str
    keep_left: bool
    xs: np.ndarray  # (nx,) x of the north-south roads
    ys: np.ndarray  # (ny,) y of the east-west roads
    lanes_ns: np.ndarray  # (nx,) lanes per direction of each north-south road
    lanes_ew: np.ndarray  # (ny,) lanes per direction of each east-west road
    roads: List[Road]
    intersections: Dict[Tuple[int, int], Intersection]
    paths: Dict[str, LanePath]
    layers: MapLayers
    bounds: Tuple[float, float, float, float]

    def drivable_contains(self, points: np.ndarray) -> np.ndarray:
        """(n,) bool: which of the points (n, 2) lie on the drivable surface."""
        import shapely

        if not hasattr(self, "_drivable"):
            self._drivable = shapely.unary_union([shapely.Polygon(p) for p in self.layers.drivable])
            shapely.prepare(self._drivable)
        return shapely.contains_xy(self._drivable, points[:, 0], points[:, 1])

    def lanes_of_road(self, road: str, direction: int) -> List[LanePath]:
        """Lanes of one road in one direction, ordered from the divider (index 0) to the curb."""
        found = [p for p in self.paths.values() if p.road == road and p.direction == direction]
        return sorted(found, key=lambda p: p.lane_index)


def _rect(center: np.ndarray, along: np.ndarray, half_along: float, half_across: float) -> np.ndarray:
    """Counter-clockwise rectangle (4, 2) around `center` with its long axis on the unit vector `along`."""
    across = np.array([-along[1], along[0]])
    a, c = along * half_along, across * half_across
    return np.array([center - a - c, center + a - c, center + a + c, center - a + c])


def _straight_arc(length: float) -> Tuple[str, float, Tuple[float, float, float]]:
    """A straight arcline path: a Dubins LSL whose two arcs have zero length."""
    return ("LSL", 999.0, (0.0, float(length), 0.0))


def _sample_segment(p0: np.ndarray, p1: np.ndarray, step: float = 0.5) -> np.ndarray:
    n = max(2, int(np.ceil(np.linalg.norm(p1 - p0) / step)) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    return p0[None] * (1 - t) + p1[None] * t


def _heading(v: np.ndarray) -> float:
    return float(np.arctan2(v[1], v[0]))


def build_city(location: str, seed: int, nx: int = 5, ny: int = 5) -> City:
    """Lay out a grid city for `location` (deterministic for `seed`)."""
    if location not in LOCATIONS:
        raise ValueError(f"unknown location {location!r}; expected one of {LOCATIONS}")
    rng = np.random.default_rng([seed, LOCATIONS.index(location)])
    ox, oy = CITY_ORIGIN[location]
    xs = ox + np.concatenate([[0.0], np.cumsum(rng.uniform(70.0, 95.0, nx - 1))])
    ys = oy + np.concatenate([[0.0], np.cumsum(rng.uniform(70.0, 95.0, ny - 1))])
    lanes_ns = rng.choice([1, 2], size=nx, p=[0.3, 0.7])
    lanes_ew = rng.choice([1, 2], size=ny, p=[0.3, 0.7])
    lanes_ns[nx // 2] = 2  # at least one two-lane road each way, for lane changes
    lanes_ew[ny // 2] = 2
    keep_left = location.startswith("singapore")

    intersections = {}
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            hx = lanes_ns[i] * LANE_WIDTH + INTERSECTION_MARGIN
            hy = lanes_ew[j] * LANE_WIDTH + INTERSECTION_MARGIN
            intersections[(i, j)] = Intersection((i, j), np.array([x, y]), hx, hy)

    roads = _build_roads(xs, ys, lanes_ns, lanes_ew, intersections)
    _add_crossings_and_stop_lines(intersections, roads, keep_left)
    paths = _build_lane_paths(roads, keep_left)
    _build_connectors(paths, roads, intersections, keep_left)
    layers = _build_layers(roads, intersections, xs, ys, lanes_ns, lanes_ew, keep_left)
    pad = 60.0
    bounds = (xs[0] - pad, ys[0] - pad, xs[-1] + pad, ys[-1] + pad)
    return City(location, keep_left, xs, ys, lanes_ns, lanes_ew, roads, intersections, paths, layers, bounds)


def _build_roads(xs, ys, lanes_ns, lanes_ew, intersections) -> List[Road]:
    """Road stretches between neighbouring intersections, plus dead-end stubs leaving the grid."""
    roads = []
    for j, y in enumerate(ys):  # east-west roads, start = west end
        for i in range(len(xs) - 1):
            a, b = intersections[(i, j)], intersections[(i + 1, j)]
            start = np.array([a.center[0] + a.half_x, y])
            end = np.array([b.center[0] - b.half_x, y])
            roads.append(Road(f"ew{j}_{i}", start, end, int(lanes_ew[j]), (i, j), (i + 1, j)))
    for i, x in enumerate(xs):  # north-south roads, start = south end
        for j in range(len(ys) - 1):
            a, b = intersections[(i, j)], intersections[(i, j + 1)]
            start = np.array([x, a.center[1] + a.half_y])
            end = np.array([x, b.center[1] - b.half_y])
            roads.append(Road(f"ns{i}_{j}", start, end, int(lanes_ns[i]), (i, j), (i, j + 1)))
    return roads


def _lane_offset(lane_index: int, direction: int, keep_left: bool) -> float:
    """Signed offset of a lane centre from the road centre, along the road's left normal."""
    side = -1.0 if not keep_left else 1.0  # keep right: travel along +direction on the right (negative left normal)
    return direction * side * (lane_index + 0.5) * LANE_WIDTH


def _build_lane_paths(roads: List[Road], keep_left: bool) -> Dict[str, LanePath]:
    paths = {}
    for road in roads:
        for direction in (1, -1):
            for k in range(road.lanes):
                offset = _lane_offset(k, direction, keep_left) * road.left_normal
                p0, p1 = road.start + offset, road.end + offset
                if direction < 0:
                    p0, p1 = p1, p0
                pts = _sample_segment(p0, p1)
                yaw = _heading(p1 - p0)
                length = float(np.linalg.norm(p1 - p0))
                token = f"lane_{road.token}_{'f' if direction > 0 else 'b'}{k}"
                paths[token] = LanePath(
                    token, pts, "lane", (*p0, yaw), (*p1, yaw), _straight_arc(length),
                    road=road.token, lane_index=k, direction=direction, lanes_total=road.lanes,
                )
    return paths


def _turn_path(p0: np.ndarray, h0: float, p1: np.ndarray, h1: float) -> Tuple[np.ndarray, str, float, tuple]:
    """Straight-arc-straight path from pose (p0, h0) to (p1, h1) for a 90 degree turn.

    Returns the sampled points (n, 2), the arcline shape ('LSL'/'RSR'), radius and the 3 segment lengths.
    """
    d0 = np.array([np.cos(h0), np.sin(h0)])
    d1 = np.array([np.cos(h1), np.sin(h1)])
    # Corner where the entry and exit lines meet: p0 + a d0 = p1 - b d1.
    a, b = np.linalg.solve(np.stack([d0, d1], axis=1), p1 - p0)
    radius = float(min(a, b))
    left = (d0[0] * d1[1] - d0[1] * d1[0]) > 0
    s0, s1 = a - radius, b - radius
    arc_start = p0 + s0 * d0
    normal = np.array([-d0[1], d0[0]]) * (1.0 if left else -1.0)
    centre = arc_start + radius * normal
    n_arc = max(8, int(np.ceil(radius * np.pi / 2 / 0.5)))
    start_angle = np.arctan2(arc_start[1] - centre[1], arc_start[0] - centre[0])
    sweep = np.linspace(0.0, np.pi / 2, n_arc) * (1.0 if left else -1.0)
    arc = centre[None] + radius * np.stack([np.cos(start_angle + sweep), np.sin(start_angle + sweep)], axis=1)
    arc_end = p1 - s1 * d1
    pts = np.concatenate([_sample_segment(p0, arc_start)[:-1], arc, _sample_segment(arc_end, p1)[1:]])
    # nuScenes arcline paths are Dubins curves (arc, straight, arc): put the one non-zero straight in the middle
    arc_len = float(radius * np.pi / 2)
    lengths = (arc_len, float(s1), 0.0) if s0 <= s1 else (0.0, float(s0), arc_len)
    return pts, ("LSL" if left else "RSR"), radius, lengths


def _build_connectors(paths, roads, intersections, keep_left) -> None:
    """Lane connectors through every intersection: straight on, and turns between the lanes that allow them."""
    ends_at: Dict[Tuple[int, int], List[LanePath]] = {k: [] for k in intersections}
    starts_at: Dict[Tuple[int, int], List[LanePath]] = {k: [] for k in intersections}
    road_by_token = {r.token: r for r in roads}
    for p in paths.values():
        road = road_by_token[p.road]
        end_node, start_node = (road.end_node, road.start_node) if p.direction > 0 else (road.start_node, road.end_node)
        ends_at[end_node].append(p)
        starts_at[start_node].append(p)
    for key in intersections:
        for lane_in in ends_at[key]:
            h_in = lane_in.end_pose[2]
            for lane_out in starts_at[key]:
                h_out = lane_out.start_pose[2]
                turn = _turn_kind(h_in, h_out)
                if turn is None or not _lanes_may_connect(lane_in, lane_out, turn, keep_left):
                    continue
                p0, p1 = np.array(lane_in.end_pose[:2]), np.array(lane_out.start_pose[:2])
                if turn == "straight":
                    pts = _sample_segment(p0, p1)
                    length = float(np.linalg.norm(p1 - p0))
                    arc = _straight_arc(length)
                else:
                    pts, shape, radius, lengths = _turn_path(p0, h_in, p1, h_out)
                    arc = (shape, radius, lengths)
                token = f"conn_{lane_in.token[5:]}_to_{lane_out.token[5:]}"
                paths[token] = LanePath(
                    token, pts, "connector", lane_in.end_pose, lane_out.start_pose, arc,
                    intersection=key, turn=turn, incoming=[lane_in.token], outgoing=[lane_out.token],
                )
                lane_in.outgoing.append(token)
                lane_out.incoming.append(token)


def _turn_kind(h_in: float, h_out: float) -> Optional[str]:
    delta = (h_out - h_in + np.pi) % (2 * np.pi) - np.pi
    if abs(delta) < 0.1:
        return "straight"
    if abs(delta - np.pi / 2) < 0.1:
        return "left"
    if abs(delta + np.pi / 2) < 0.1:
        return "right"
    return None  # U-turn


def _lanes_may_connect(lane_in: LanePath, lane_out: LanePath, turn: str, keep_left: bool) -> bool:
    """Straight: lane k to lane min(k, n_out - 1). Near-side turn: curb lane to curb lane. Far-side: inner to inner."""
    if turn == "straight":
        return lane_out.lane_index == min(lane_in.lane_index, lane_out.lanes_total - 1)
    near_side = "left" if keep_left else "right"
    if turn == near_side:
        return lane_in.lane_index == lane_in.lanes_total - 1 and lane_out.lane_index == lane_out.lanes_total - 1
    return lane_in.lane_index == 0 and lane_out.lane_index == 0


def _add_crossings_and_stop_lines(intersections, roads, keep_left) -> None:
    """A zebra crossing across every approach, and a stop line across its incoming lanes."""
    for road in roads:
        for node, sign, approach_dir in ((road.start_node, 1.0, -1), (road.end_node, -1.0, 1)):
            inter = intersections[node]
            edge = road.start if sign > 0 else road.end
            along = road.direction * sign  # pointing away from the intersection into the road
            c_cross = edge + along * (CROSSING_DEPTH / 2)
            cross = _rect(c_cross, along, CROSSING_DEPTH / 2, road.half_width)
            # incoming lanes travel towards the intersection: direction approach_dir along the road
            side = _lane_offset(0, approach_dir, keep_left)  # sign of their offset
            half = road.half_width / 2
            c_stop = edge + along * (CROSSING_DEPTH + STOP_LINE_GAP + STOP_LINE_WIDTH / 2)
            c_stop = c_stop + road.left_normal * np.sign(side) * half
            stop = _rect(c_stop, along, STOP_LINE_WIDTH / 2, half)
            name = _approach_name(along)
            inter.crossings[name] = cross
            inter.stop_lines[name] = stop


def _approach_name(away: np.ndarray) -> str:
    if abs(away[0]) > abs(away[1]):
        return "E" if away[0] > 0 else "W"
    return "N" if away[1] > 0 else "S"


def _corner_fillets(inter: Intersection, lanes_ns: np.ndarray, lanes_ew: np.ndarray):
    """The four rounded curb corners of an intersection box: box corner squares minus a disk (shapely)."""
    from shapely.geometry import Point, box

    i, j = inter.index
    wx, wy = lanes_ns[i] * LANE_WIDTH, lanes_ew[j] * LANE_WIDTH
    cx, cy = inter.center
    out = []
    for sx in (-1.0, 1.0):
        for sy in (-1.0, 1.0):
            x_in, y_in = cx + sx * wx, cy + sy * wy
            x_out, y_out = cx + sx * inter.half_x, cy + sy * inter.half_y
            square = box(min(x_in, x_out), min(y_in, y_out), max(x_in, x_out), max(y_in, y_out))
            out.append(square.difference(Point(x_out, y_out).buffer(INTERSECTION_MARGIN, quad_segs=8)))
    return out


def _build_layers(roads, intersections, xs, ys, lanes_ns, lanes_ew, keep_left) -> MapLayers:
    """Map layers in the global frame. Dividers stop at the crossings; boundaries are the curbs."""
    import shapely
    from shapely.geometry import Polygon, box
    from shapely.geometry.polygon import orient

    layers = MapLayers()
    pieces = []
    for inter in intersections.values():
        i, j = inter.index
        cx, cy = inter.center
        wx, wy = lanes_ns[i] * LANE_WIDTH, lanes_ew[j] * LANE_WIDTH
        pieces.append(box(cx - wx, cy - inter.half_y, cx + wx, cy + inter.half_y))  # the cross shape
        pieces.append(box(cx - inter.half_x, cy - wy, cx + inter.half_x, cy + wy))
        pieces.extend(_corner_fillets(inter, lanes_ns, lanes_ew))
    for road in roads:
        mid = 0.5 * (road.start + road.end)
        pieces.append(Polygon(_rect(mid, road.direction, road.length / 2, road.half_width)))
    drivable = shapely.unary_union(pieces).buffer(0.01).buffer(-0.01)  # close hairline seams
    drivable = shapely.simplify(drivable, 0.005)
    polys = list(drivable.geoms) if drivable.geom_type == "MultiPolygon" else [drivable]
    for piece in pieces:  # simple polygons whose union is the drivable surface (no holes, easy to fill)
        layers.drivable.append(np.asarray(orient(piece, 1.0).exterior.coords)[:-1])
    for poly in polys:
        layers.road_boundaries.append(np.asarray(poly.exterior.coords))
        layers.road_boundaries.extend(np.asarray(ring.coords) for ring in poly.interiors)
    # Sidewalks: the part of every block next to the curb; the block interior behind it is scenery.
    for i in range(len(xs) - 1):
        for j in range(len(ys) - 1):
            x0 = xs[i] + lanes_ns[i] * LANE_WIDTH
            x1 = xs[i + 1] - lanes_ns[i + 1] * LANE_WIDTH
            y0 = ys[j] + lanes_ew[j] * LANE_WIDTH
            y1 = ys[j + 1] - lanes_ew[j + 1] * LANE_WIDTH
            outer = box(x0, y0, x1, y1).difference(drivable)
            outer = max(outer.geoms, key=lambda g: g.area) if outer.geom_type == "MultiPolygon" else outer
            s = SIDEWALK_WIDTH
            layers.walkways.append(np.asarray(orient(outer, 1.0).exterior.coords)[:-1])
            layers.blocks.append(np.array([[x0 + s, y0 + s], [x1 - s, y0 + s], [x1 - s, y1 - s], [x0 + s, y1 - s]]))
    for inter in intersections.values():
        layers.ped_crossings.extend(inter.crossings.values())
        layers.stop_lines.extend(inter.stop_lines.values())
    for road in roads:
        margin = CROSSING_DEPTH + STOP_LINE_GAP
        a = road.start + road.direction * margin
        b = road.end - road.direction * margin
        layers.road_dividers.append(np.stack([a, b]))
        for direction in (1, -1):
            for k in range(road.lanes - 1):
                off = 0.5 * (_lane_offset(k, direction, keep_left) + _lane_offset(k + 1, direction, keep_left))
                layers.lane_dividers.append(np.stack([a, b]) + off * road.left_normal)
    return layers
