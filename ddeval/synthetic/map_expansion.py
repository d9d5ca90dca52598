"""Write a city as a nuScenes map-expansion JSON (version 1.3) and its semantic-prior PNG (global frame, metres)."""
from __future__ import annotations

import hashlib
from typing import Dict, List

import numpy as np

from ddeval.synthetic.city import LANE_WIDTH, City, LanePath, _rect
from ddeval.synthetic.tokens import token

MAP_VERSION = "1.3"
MASK_RESOLUTION = 0.1  # metres per pixel of the semantic prior, as the devkit's MapMask assumes


class _Builder:
    """Accumulates nodes, lines and polygons with deterministic tokens."""

    def __init__(self, location: str):
        self.location = location
        self.node: List[dict] = []
        self.line: List[dict] = []
        self.polygon: List[dict] = []

    def token(self, *key) -> str:
        return token(self.location, *key)

    def nodes(self, points: np.ndarray, key) -> List[str]:
        # token(location, "node", key, k) with the tuple's repr built once per ring (the same string, so the same
        # MD5): this loop writes every map vertex, the bulk of make-synthetic's map time
        prefix = f"({self.location!r}, 'node', {key!r}, "
        tokens = []
        for k, (x, y) in enumerate(np.asarray(points, dtype=np.float64).tolist()):
            t = hashlib.md5(f"{prefix}{k!r})".encode()).hexdigest()
            self.node.append({"token": t, "x": round(x, 6), "y": round(y, 6)})
            tokens.append(t)
        return tokens

    def add_line(self, points: np.ndarray, key) -> str:
        t = self.token("line", key)
        self.line.append({"token": t, "node_tokens": self.nodes(points, ("line", key))})
        return t

    def add_polygon(self, shape, key) -> str:
        """`shape`: an (n, 2) ring or a shapely Polygon (holes kept); written counter-clockwise, holes clockwise."""
        from shapely.geometry.polygon import orient

        t = self.token("polygon", key)
        if isinstance(shape, np.ndarray) or not shape.interiors:
            ring = shape if isinstance(shape, np.ndarray) else np.asarray(shape.exterior.coords)
            exterior, holes = _counter_clockwise(ring), []
        else:
            poly = orient(shape, 1.0)
            exterior = np.asarray(poly.exterior.coords)[:-1]
            holes = [{"node_tokens": self.nodes(np.asarray(r.coords)[:-1], ("hole", key, h))}
                     for h, r in enumerate(poly.interiors)]
        self.polygon.append({"token": t, "exterior_node_tokens": self.nodes(exterior, ("poly", key)), "holes": holes})
        return t


def _counter_clockwise(ring: np.ndarray) -> np.ndarray:
    """An open (n, 2) ring (float64) counter-clockwise from its first vertex: what shapely's ``orient(Polygon(ring),
    1.0)`` gives (reversed, first vertex kept, when the shoelace area is negative), without building the polygon."""
    ring = np.asarray(ring, dtype=np.float64)
    if len(ring) > 1 and np.array_equal(ring[0], ring[-1]):
        ring = ring[:-1]
    x, y = ring[:, 0], ring[:, 1]
    area = 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    return ring if area >= 0.0 else np.concatenate([ring[:1], ring[:0:-1]])


def city_to_map_json(city: City) -> Dict:
    """The map-expansion dictionary of `city`, with every layer the devkit's NuScenesMap reads."""
    import shapely
    from shapely.geometry import LineString, Polygon

    b = _Builder(city.location)
    out: Dict = {"version": MAP_VERSION, "canvas_edge": [float(city.bounds[2] + 50.0), float(city.bounds[3] + 50.0)]}
    layers = city.layers
    drivable = shapely.unary_union([Polygon(p) for p in layers.drivable]).buffer(0.01).buffer(-0.01)
    drivable_polys = list(drivable.geoms) if drivable.geom_type == "MultiPolygon" else [drivable]
    da_token = b.token("drivable_area")
    out["drivable_area"] = [{"token": da_token,
                             "polygon_tokens": [b.add_polygon(p, ("da", k)) for k, p in enumerate(drivable_polys)]}]
    out["road_segment"], out["road_block"], out["road_divider"] = [], [], []
    segment_of_road = {}
    for road in city.roads:
        mid = 0.5 * (road.start + road.end)
        seg = b.token("road_segment", road.token)
        segment_of_road[road.token] = seg
        out["road_segment"].append({"token": seg, "polygon_token": b.add_polygon(
            _rect(mid, road.direction, road.length / 2, road.half_width), ("rs", road.token)),
            "is_intersection": False, "drivable_area_token": da_token})
        for direction in (1, -1):
            centre = mid - road.left_normal * direction * road.half_width / 2 * (-1 if city.keep_left else 1)
            out["road_block"].append({"token": b.token("road_block", road.token, direction), "polygon_token":
                                      b.add_polygon(_rect(centre, road.direction, road.length / 2, road.half_width / 2),
                                                    ("rb", road.token, direction)),
                                      "from_edge_line_token": None, "to_edge_line_token": None,
                                      "road_segment_token": seg})
    for k, line in enumerate(layers.road_dividers):
        road = city.roads[k]
        out["road_divider"].append({"token": b.token("road_divider", k), "line_token": b.add_line(line, ("rd", k)),
                                    "road_segment_token": segment_of_road[road.token]})
    for key, inter in city.intersections.items():
        area = drivable.intersection(Polygon(inter.polygon))
        area = max(area.geoms, key=lambda g: g.area) if area.geom_type == "MultiPolygon" else area
        out["road_segment"].append({"token": b.token("road_segment", key), "polygon_token":
                                    b.add_polygon(area, ("is", key)), "is_intersection": True,
                                    "drivable_area_token": da_token})
    out["lane"], out["lane_connector"] = [], []
    for path in city.paths.values():
        if path.kind == "lane":
            out["lane"].append(_lane_record(b, path))
        else:
            ring = LineString(path.points).buffer(LANE_WIDTH / 2, cap_style="flat")
            polygon = b.add_polygon(ring, ("lc", path.token))
            out["lane_connector"].append({"token": path.token, "polygon_token": polygon})
    out["lane_divider"] = [{"token": b.token("lane_divider", k), "line_token": b.add_line(line, ("ld", k)),
                            "lane_divider_segments": [{"node_token": None, "segment_type": "DOUBLE_DASHED_WHITE"}]}
                           for k, line in enumerate(layers.lane_dividers)]
    out["ped_crossing"], out["stop_line"], out["traffic_light"] = [], [], []
    for key, inter in city.intersections.items():
        for approach, ring in inter.crossings.items():
            pc = b.token("ped_crossing", key, approach)
            out["ped_crossing"].append({"token": pc, "polygon_token": b.add_polygon(ring, ("pc", key, approach)),
                                        "road_segment_token": None})
            tl = b.token("traffic_light", key, approach)
            stop = inter.stop_lines[approach]
            out["traffic_light"].append({"token": tl, "line_token": b.add_line(stop[:2], ("tl", key, approach)),
                                         "traffic_light_type": "VERTICAL", "from_road_block_token": None,
                                         "items": [], "pose": {"tx": float(stop[0, 0]), "ty": float(stop[0, 1]),
                                                               "tz": 5.0, "rx": 0.0, "ry": 0.0, "rz": 0.0}})
            out["stop_line"].append({"token": b.token("stop_line", key, approach), "polygon_token":
                                     b.add_polygon(stop, ("sl", key, approach)), "stop_line_type": "TRAFFIC_LIGHT",
                                     "ped_crossing_tokens": [pc], "traffic_light_tokens": [tl],
                                     "road_block_token": None})
    out["walkway"] = [{"token": b.token("walkway", k),
                       "polygon_token": b.add_polygon(Polygon(ring, [block[::-1]]), ("ww", k))}
                      for k, (ring, block) in enumerate(zip(layers.walkways, layers.blocks))]
    out["carpark_area"] = []
    out["arcline_path_3"] = {p.token: [_arcline(p)] for p in city.paths.values()}
    out["connectivity"] = {p.token: {"incoming": list(p.incoming), "outgoing": list(p.outgoing)}
                           for p in city.paths.values()}
    out["node"], out["line"], out["polygon"] = b.node, b.line, b.polygon
    return out


def _lane_record(b: _Builder, path: LanePath) -> dict:
    start, end = np.array(path.start_pose[:2]), np.array(path.end_pose[:2])
    along = (end - start) / np.linalg.norm(end - start)
    ring = _rect(0.5 * (start + end), along, np.linalg.norm(end - start) / 2, LANE_WIDTH / 2)
    return {"token": path.token, "polygon_token": b.add_polygon(ring, ("lane", path.token)), "lane_type": "CAR",
            "from_edge_line_token": None, "to_edge_line_token": None,
            "left_lane_divider_segments": [], "right_lane_divider_segments": []}


def _arcline(path: LanePath) -> dict:
    shape, radius, lengths = path.arc
    return {"start_pose": [float(v) for v in path.start_pose], "end_pose": [float(v) for v in path.end_pose],
            "shape": shape, "radius": float(radius), "segment_length": [float(v) for v in lengths]}


def semantic_prior_mask(city: City) -> np.ndarray:
    """Drivable-area mask (H, W) uint8 (255 = drivable) over [0, canvas] at MASK_RESOLUTION, row 0 = max y."""
    import cv2

    width_m, height_m = city.bounds[2] + 50.0, city.bounds[3] + 50.0
    w, h = int(np.ceil(width_m / MASK_RESOLUTION)), int(np.ceil(height_m / MASK_RESOLUTION))
    mask = np.zeros((h, w), dtype=np.uint8)
    for poly in city.layers.drivable:
        px = np.stack([poly[:, 0] / MASK_RESOLUTION, h - poly[:, 1] / MASK_RESOLUTION], axis=1)
        cv2.fillPoly(mask, [np.round(px).astype(np.int32)], 255)
    return mask
