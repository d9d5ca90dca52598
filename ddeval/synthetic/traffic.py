"""Traffic for one scene: routes on the city's lanes, traffic lights, and a car-following simulation.

Vehicles (the ego included) follow lane paths with the Intelligent Driver Model: they keep their distance to
whatever stands in their path corridor (vehicles, cyclists, pedestrians, static objects), slow down for curves and
stop at red lights. Pedestrians walk along sidewalks and cross at zebra crossings on their walk phase (one per
scene may cross mid-block in front of the ego). Barriers and cones stand at the curbs.
All positions are global (map frame), metres; time in seconds from the scene start.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from ddeval.synthetic.city import City, LanePath

SIM_DT = 0.05  # seconds per simulation step
WARMUP = 8.0  # seconds simulated before the scene starts
CYCLE = (("NS", "through"), ("", ""), ("NS", "far"), ("", ""), ("EW", "through"), ("", ""), ("EW", "far"), ("", ""))
PHASE_LEN = (7.0, 1.0, 4.0, 1.0, 7.0, 1.0, 4.0, 1.0)

# category: (wlh mean, wlh spread, kind)
SIZES = {
    "vehicle.car": ((1.95, 4.6, 1.7), (0.1, 0.3, 0.15)),
    "vehicle.truck": ((2.5, 7.5, 3.0), (0.1, 1.0, 0.3)),
    "vehicle.bus.rigid": ((2.9, 11.0, 3.4), (0.05, 0.6, 0.1)),
    "vehicle.construction": ((2.8, 6.5, 3.2), (0.2, 0.8, 0.3)),
    "vehicle.trailer": ((2.6, 10.0, 3.6), (0.1, 1.0, 0.2)),
    "vehicle.motorcycle": ((0.8, 2.1, 1.5), (0.05, 0.1, 0.1)),
    "vehicle.bicycle": ((0.6, 1.75, 1.3), (0.05, 0.1, 0.1)),
    "human.pedestrian.adult": ((0.67, 0.73, 1.75), (0.08, 0.1, 0.1)),
    "human.pedestrian.child": ((0.5, 0.5, 1.2), (0.05, 0.05, 0.1)),
    "movable_object.barrier": ((2.4, 0.55, 1.0), (0.3, 0.1, 0.1)),
    "movable_object.trafficcone": ((0.42, 0.42, 0.85), (0.04, 0.04, 0.1)),
}


@dataclass
class Route:
    """A path through the lane graph: dense points (n, 2), arc length (n,), and where its red lights may be."""

    points: np.ndarray
    s: np.ndarray
    speed_limit: np.ndarray  # (n,) curve speed limit at each point, m/s
    stops: List[Tuple[float, Tuple[int, int], str, str]]  # (s of the stop line, intersection, axis, turn class)

    def position(self, s: np.ndarray | float) -> np.ndarray:
        s = np.clip(s, 0.0, self.s[-1])
        return np.stack([np.interp(s, self.s, self.points[:, 0]), np.interp(s, self.s, self.points[:, 1])], -1)

    def heading(self, s: np.ndarray | float) -> np.ndarray:
        a = self.position(np.asarray(s) - 0.5)
        b = self.position(np.asarray(s) + 0.5)
        d = b - a
        return np.arctan2(d[..., 1], d[..., 0])


@dataclass
class Agent:
    """One traffic participant; `route` is None for static objects."""

    id: int
    category: str
    wlh: np.ndarray
    kind: str  # 'vehicle', 'cyclist', 'pedestrian', 'static'
    route: Optional[Route]
    s0: float = 0.0
    v0: float = 0.0  # desired speed
    is_ego: bool = False
    static_pose: Optional[Tuple[float, float, float]] = None  # x, y, yaw
    waits_at: List[Tuple[float, Tuple[int, int], str]] = field(default_factory=list)  # pedestrian crossings


@dataclass
class Trajectories:
    """Simulated states, sampled every SIM_DT from -WARMUP: xy (A, S, 2), yaw (A, S), speed (A, S), accel (A, S)."""

    times: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    accel: np.ndarray

    def at(self, t: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Linear interpolation of (xy (A, 2), yaw (A,), speed (A,)) at time t (s)."""
        xy, yaw, speed = self._lerp(slice(None), np.array([t]))
        return xy[:, 0], yaw[:, 0], speed[:, 0]

    def track(self, agent: int, times: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One agent's (xy (N, 2), yaw (N,), speed (N,)) at times (N,) s, interpolated as `at` does."""
        xy, yaw, speed = self._lerp(slice(agent, agent + 1), np.asarray(times, np.float64))
        return xy[0], yaw[0], speed[0]

    def _lerp(self, rows: slice, times: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(xy (R, N, 2), yaw (R, N), speed (R, N)) of agents `rows` at times (N,); yaw along the shorter way."""
        k = np.clip((times - self.times[0]) / SIM_DT, 0, len(self.times) - 1.000001)
        i = k.astype(np.int64)
        w = k - i
        xy = self.xy[rows][:, i] * (1 - w)[:, None] + self.xy[rows][:, i + 1] * w[:, None]
        yaw0, yaw1 = self.yaw[rows][:, i], self.yaw[rows][:, i + 1]
        dyaw = (yaw1 - yaw0 + np.pi) % (2 * np.pi) - np.pi
        speed = self.speed[rows][:, i] * (1 - w) + self.speed[rows][:, i + 1] * w
        return xy, yaw0 + w * dyaw, speed


AXES = ("", "NS", "EW")  # signal axis codes: 0 = nobody, 1 = north-south, 2 = east-west
TURN_CLASSES = ("", "through", "far", "all")  # movement class codes; 'all' (3) only in the ego's overrides
_PHASE_ENDS = np.cumsum(PHASE_LEN)  # seconds into the cycle at which each phase ends
# codes of each phase, plus a last entry for a cycle position that rounds up to the cycle length
_PHASE_AXIS = np.array([AXES.index(a) for a, _ in CYCLE] + [0])
_PHASE_CLASS = np.array([TURN_CLASSES.index(c) for _, c in CYCLE] + [0])


def signal_phase(t: float, offsets: np.ndarray) -> np.ndarray:
    """Index (N,) into CYCLE of the phase that has green at time t (s) for intersections whose cycles start at
    -offsets (N,) s; len(CYCLE) where (t + offset) mod cycle rounds to the cycle length (nobody has green)."""
    u = (t + offsets) % _PHASE_ENDS[-1]
    return np.searchsorted(_PHASE_ENDS, u, side="right")


class Signals:
    """Fixed-time signals, except that the lights on the ego's route are actuated by the ego.

    When the ego is within 60 m of one of its stop lines, that intersection gives the ego's movement green (and
    everyone else red), unless the stop is one where the ego must wait: then it stays red until the ego has stood
    still (queued or at the line) for `wait` seconds. Everybody (vehicles and pedestrians) obeys the same lights.
    Intersections are numbered in the order of `offsets`; `index[node]` is that number.
    """

    def __init__(self, offsets: Dict[Tuple[int, int], float], ego_stops: Sequence[tuple], waits: Dict[int, float]):
        self.index = {node: k for k, node in enumerate(offsets)}
        self.offsets = np.array([offsets[node] for node in offsets], dtype=np.float64)
        self.ego_stops = list(ego_stops)
        self.waits = dict(waits)
        self.override: Dict[Tuple[int, int], Tuple[str, str]] = {}
        self._stopped_since: Optional[float] = None

    def update(self, t: float, ego_front_s: float, ego_speed: float) -> None:
        self.override = {}
        self._stopped_since = (self._stopped_since if self._stopped_since is not None else t) if ego_speed < 0.1 \
            else None
        for k, (stop_s, node, axis, turn_class) in enumerate(self.ego_stops):
            if not (-3.0 < stop_s - ego_front_s < 60.0):
                continue
            wait = self.waits.get(k, 0.0)
            held = wait > 0 and not (self._stopped_since is not None and t - self._stopped_since >= wait)
            if not held:
                self.waits.pop(k, None)  # once released, the light stays green for the ego
            other = "EW" if axis == "NS" else "NS"
            # the ego's whole approach gets green, so that whoever queues ahead of the ego can clear
            self.override[node] = (other, "through") if held else (axis, "all")

    def table(self, t: float) -> Tuple[np.ndarray, np.ndarray]:
        """(axis code (N,), movement class code (N,)) that has green at each intersection at time t."""
        phase = signal_phase(t, self.offsets)
        axis, turn_class = _PHASE_AXIS[phase], _PHASE_CLASS[phase]
        for node, (a, c) in self.override.items():
            axis[self.index[node]], turn_class[self.index[node]] = AXES.index(a), TURN_CLASSES.index(c)
        return axis, turn_class


@dataclass
class StopTable:
    """Per agent, the stop lines (or crossings) it must obey, padded to K: s (R, K) arc length (inf = padding),
    node (R, K) intersection number, axis (R, K) and movement class (R, K) codes (AXES, TURN_CLASSES)."""

    s: np.ndarray
    node: np.ndarray
    axis: np.ndarray
    turn_class: np.ndarray

    @staticmethod
    def of(stops: Sequence[Sequence[tuple]], index: Dict[Tuple[int, int], int]) -> "StopTable":
        """From per-agent lists of (s, node, axis, turn class); any list may be empty, and so may `stops`."""
        k = max([len(x) for x in stops] + [1])
        table = StopTable(np.full((len(stops), k), np.inf), *(np.zeros((len(stops), k), np.int64) for _ in range(3)))
        for r, agent_stops in enumerate(stops):
            for j, (stop_s, node, axis, turn_class) in enumerate(agent_stops):
                table.s[r, j], table.node[r, j] = stop_s, index[node]
                table.axis[r, j], table.turn_class[r, j] = AXES.index(axis), TURN_CLASSES.index(turn_class)
        return table

    def green(self, lights: Tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """(R, K) bool: whether each movement may go under `lights` (from Signals.table)."""
        axis, turn_class = lights[0][self.node], lights[1][self.node]
        return (axis == self.axis) & ((turn_class == self.turn_class) | (turn_class == TURN_CLASSES.index("all")))


def _turn_class(turn: str, keep_left: bool) -> str:
    """Straight and near-side turns share a phase ('through'); far-side turns have their own ('far')."""
    near = "left" if keep_left else "right"
    return "through" if turn in ("straight", near) else "far"


def _curve_speed_limit(points: np.ndarray, lateral_accel: float = 2.2, v_max: float = 20.0) -> np.ndarray:
    if len(points) < 5:
        return np.full(len(points), v_max)
    d1 = np.gradient(points, axis=0)
    d2 = np.gradient(d1, axis=0)
    speed = np.linalg.norm(d1, axis=1) + 1e-9
    curvature = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / speed**3
    curvature = np.convolve(curvature, np.ones(5) / 5, mode="same")
    return np.minimum(v_max, np.sqrt(lateral_accel / np.maximum(curvature, 1e-6)))


def make_route(points: np.ndarray, stops=()) -> Route:
    """Route from dense points, dropping repeated points."""
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-6])
    points = points[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    return Route(points, s, _curve_speed_limit(points), list(stops))


def _axis_of(path: LanePath) -> str:
    yaw = path.start_pose[2]
    return "EW" if abs(np.cos(yaw)) > 0.7 else "NS"


def lane_sequence_route(city: City, paths: Sequence[str], lateral: Optional[np.ndarray] = None) -> Route:
    """Concatenate lane/connector centre lines; record a stop line before every connector."""
    pieces, stops, s_total = [], [], 0.0
    for token in paths:
        p = city.paths[token]
        pts = p.points if not pieces else p.points[1:]
        if p.kind == "connector":
            # the stop line lies 4 + 1 + 0.4 m before the lane end (crossing depth + gap + line)
            stops.append((s_total - 5.6, p.intersection, _axis_of(city.paths[p.incoming[0]]),
                          _turn_class(p.turn, city.keep_left)))
        if len(pts):
            seg = np.linalg.norm(np.diff(np.concatenate([pieces[-1][-1:], pts]) if pieces else pts, axis=0), axis=1)
            s_total += float(seg.sum())
            pieces.append(pts)
    return make_route(np.concatenate(pieces), stops)


def random_lane_walk(city: City, start: str, length: float, rng: np.random.Generator,
                     turns: Sequence[str] = ()) -> List[str]:
    """A lane/connector token sequence of at least `length` metres starting on lane `start`.

    `turns` asks for these manoeuvres at the next intersections (in order) when the lane allows them;
    dead ends are avoided by a short look-ahead.
    """
    seq, total, wanted = [start], _polyline_length(city.paths[start].points), list(turns)
    current = start
    while total < length:
        options = [o for o in city.paths[current].outgoing if _has_future(city, city.paths[o].outgoing[0], 2)]
        if not options:
            break
        if wanted:
            match = [o for o in options if city.paths[o].turn == wanted[0]]
            if match:
                options = match
                wanted.pop(0)
        conn = options[int(rng.integers(len(options)))]
        lane = city.paths[conn].outgoing[0]
        seq += [conn, lane]
        total += _polyline_length(city.paths[conn].points) + _polyline_length(city.paths[lane].points)
        current = lane
    return seq


def _has_future(city: City, lane: str, depth: int) -> bool:
    if depth == 0:
        return True
    return any(_has_future(city, city.paths[o].outgoing[0], depth - 1) for o in city.paths[lane].outgoing)


def ego_lane_plan(city: City, start_lane: str, turns: Sequence[str], length: float,
                  rng: np.random.Generator) -> Tuple[Route, List[str]]:
    """The ego's route: lanes chosen so that the requested turns are possible, with lane changes where needed.

    On a two-lane stretch the ego changes lanes when the next turn needs the other lane, and sometimes
    moves out and back (overtaking) when it goes straight on. Returns the route and the lane/connector tokens.
    """
    wanted = list(turns)
    lane = city.paths[start_lane]
    pieces, tokens, stops = [], [], []
    total = 0.0
    while total < length:
        options = [o for o in _stretch_connectors(city, lane) if _has_future(city, city.paths[o].outgoing[0], 2)]
        if not options:
            break
        match = [o for o in options if wanted and city.paths[o].turn == wanted[0]]
        if match:
            wanted.pop(0)
        pool = match or options
        conn = city.paths[pool[int(rng.integers(len(pool)))]]
        exit_lane = city.paths[conn.incoming[0]]
        neighbours = city.lanes_of_road(lane.road, lane.direction)
        other = next((p for p in neighbours if p.token != lane.token), None)
        along = _lane_change_points(lane, exit_lane, other, rng, overtake=conn.turn == "straight")
        for piece in (along, conn.points):
            piece = piece[1:] if pieces else piece
            total += _polyline_length(np.concatenate([pieces[-1][-1:], piece]) if pieces else piece)
            pieces.append(piece)
        stop_s = total - _polyline_length(conn.points) - 5.6  # stop line: crossing depth + gap + line width
        stops.append((stop_s, conn.intersection, _axis_of(exit_lane), _turn_class(conn.turn, city.keep_left)))
        tokens += [exit_lane.token, conn.token]
        lane = city.paths[conn.outgoing[0]]
    pieces.append(lane.points[1:])
    tokens.append(lane.token)
    return make_route(np.concatenate(pieces), stops), tokens


def _polyline_length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum()) if len(points) > 1 else 0.0


def _stretch_connectors(city: City, lane: LanePath) -> List[str]:
    """Connectors leaving any lane of the stretch (same road and direction) that `lane` is on."""
    return [o for other in city.lanes_of_road(lane.road, lane.direction) for o in other.outgoing]


def _lane_change_points(current: LanePath, target: LanePath, other: Optional[LanePath],
                        rng: np.random.Generator, overtake: bool) -> np.ndarray:
    """Centre line (n, 2) along a stretch from `current` to `target` lane, or out to `other` and back."""
    pts = current.points
    u = np.linspace(0.0, 1.0, len(pts))
    length = _polyline_length(pts)
    span = min(0.4, 30.0 / max(length, 1.0))  # a lane change takes about 30 m
    if current.token != target.token:
        start = rng.uniform(0.1, max(0.11, 0.7 - span))
        return pts + _smoothstep((u - start) / span)[:, None] * (target.points - pts)
    if overtake and other is not None and length > 70.0 and rng.random() < 0.6:
        start = rng.uniform(0.05, 0.2)
        w = _smoothstep((u - start) / span) - _smoothstep((u - start - span - 0.2) / span)
        return pts + w[:, None] * (other.points - pts)
    return pts


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


IDM_ACCEL, IDM_BRAKE, IDM_HEADWAY, IDM_MIN_GAP = 1.6, 2.5, 1.3, 2.0
LOOKAHEAD = np.arange(1.0, 45.0, 1.0)  # metres ahead checked for obstacles


class RouteBank:
    """All agents' routes in one concatenated arc-length axis, so positions of every agent come from one interp.

    Agent i's arc length s maps to offset[i] + clip(s, 0, length[i]); static agents get a one-point route.
    """

    GAP = 10.0  # metres between consecutive routes on the shared axis (keeps interpolation inside a route)

    def __init__(self, agents: List[Agent]):
        xs, ys, ss, limits, offsets, lengths, start = [], [], [], [], [], [], 0.0
        for a in agents:
            route = a.route or make_route(np.array([a.static_pose[:2], a.static_pose[:2]]) + [[0, 0], [1e-3, 0]])
            xs.append(route.points[:, 0])
            ys.append(route.points[:, 1])
            ss.append(route.s + start)
            limits.append(route.speed_limit)
            offsets.append(start)
            lengths.append(route.s[-1])
            start += route.s[-1] + self.GAP
        self.x, self.y, self.s = np.concatenate(xs), np.concatenate(ys), np.concatenate(ss)
        self.limit = np.concatenate(limits)
        self.offset, self.length = np.array(offsets), np.array(lengths)

    def _axis(self, s: np.ndarray, rows: np.ndarray) -> np.ndarray:
        return self.offset[rows] + np.clip(s, 0.0, self.length[rows])

    def position(self, s: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Positions (..., 2) of agents `rows` at arc lengths s (same shape as rows, broadcast)."""
        return self._xy(self._axis(s, rows))

    def _xy(self, u: np.ndarray) -> np.ndarray:
        """Positions (..., 2) at points u (...) of the shared arc-length axis."""
        return np.stack([np.interp(u, self.s, self.x), np.interp(u, self.s, self.y)], axis=-1)

    def pose(self, s: np.ndarray, rows: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Positions (N, 2) and headings (N,) rad of agents `rows` (N,) at arc lengths s (N,); the heading is that
        of the chord from s - 0.5 to s + 0.5 m. One interpolation for the three arc lengths of every agent."""
        n = len(s)
        xy = self.position(np.concatenate([s, s + 0.5, s - 0.5]), np.concatenate([rows, rows, rows]))
        d = xy[n:2 * n] - xy[2 * n:]
        return xy[:n], np.arctan2(d[:, 1], d[:, 0])

    def speed_limit(self, s: np.ndarray, rows: np.ndarray) -> np.ndarray:
        return np.interp(self._axis(s, rows), self.s, self.limit)

    def along(self, s: np.ndarray, rows: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Positions (..., 2) and speed limits (...) of agents `rows` at arc lengths s (broadcast together)."""
        u = self._axis(s, rows)
        return self._xy(u), np.interp(u, self.s, self.limit)


def simulate(agents: List[Agent], duration: float, signals: Signals) -> Trajectories:
    """Run the traffic from -WARMUP to `duration` s; returns every agent's states every SIM_DT.

    Any kind of agent may be absent (no static objects, pedestrians or other vehicles); agent 0 is the ego.
    """
    times = np.arange(-WARMUP, duration + SIM_DT / 2, SIM_DT)
    n = len(agents)
    bank = RouteBank(agents)
    everyone = np.arange(n)
    s = np.array([a.s0 for a in agents], dtype=np.float64)
    v = np.array([a.v0 if a.kind in ("vehicle", "cyclist") else 0.0 for a in agents]) * 0.8
    v0 = np.array([a.v0 for a in agents])
    kinds = np.array([a.kind for a in agents])
    shape = {"width": np.array([a.wlh[0] for a in agents]), "length": np.array([a.wlh[1] for a in agents]),
             "moving": (kinds != "pedestrian") & (kinds != "static")}
    shape["reach"] = 0.5 * np.hypot(shape["width"], shape["length"])
    static = np.array([a.route is None for a in agents])
    static_rows = np.flatnonzero(static)
    static_pose = np.array([agents[i].static_pose for i in static_rows], dtype=np.float64).reshape(-1, 3)
    drivers = np.flatnonzero(np.isin(kinds, ("vehicle", "cyclist")) & ~static)
    walkers = np.flatnonzero((kinds == "pedestrian") & ~static)
    stops = StopTable.of([agents[i].route.stops for i in drivers], signals.index)
    crossings = StopTable.of([[(sw, node, axis, "through") for sw, node, axis in agents[i].waits_at]
                              for i in walkers], signals.index)
    xy, yaw = np.zeros((n, len(times), 2)), np.zeros((n, len(times)))
    speed, accel = np.zeros((n, len(times))), np.zeros((n, len(times)))
    for k, t in enumerate(times):
        signals.update(t, s[0] + 0.5 * shape["length"][0], v[0])  # agent 0 is the ego
        lights = signals.table(t)
        pos, head = bank.pose(s, everyone)
        pos[static_rows], head[static_rows] = static_pose[:, :2], static_pose[:, 2]  # (S, 2), (S,); S may be 0
        xy[:, k], yaw[:, k], speed[:, k] = pos, head, v
        a = np.zeros(n)
        ahead, ahead_limit = bank.along(s[drivers, None] + LOOKAHEAD[None], drivers[:, None])  # (R, L, 2), (R, L)
        gap, lead_v = _nearest_obstacles(drivers, ahead, pos, head, v, shape)
        gap, lead_v = _red_lights(stops, stops.green(lights), s[drivers], v[drivers], shape["length"][drivers],
                                  gap, lead_v)
        cap = _speed_caps(v0[drivers], bank.speed_limit(s[drivers], drivers), ahead_limit)
        a[drivers] = _idm(v[drivers], cap, gap, lead_v)
        waiting = _waiting(crossings, crossings.green(lights), s[walkers])
        a[walkers] = np.clip((np.where(waiting, 0.0, v0[walkers]) - v[walkers]) / 0.5, -3.0, 1.0)
        accel[:, k] = a
        v = np.maximum(0.0, v + a * SIM_DT)
        s = s + v * SIM_DT * ~static
    return Trajectories(times, xy, yaw, speed, accel)


def _speed_caps(v0: np.ndarray, limit_here: np.ndarray, limit_ahead: np.ndarray) -> np.ndarray:
    """Desired speeds (R,) m/s: v0 (R,), lowered to the speed limit where the agent is (R,) and so that every curve
    limit ahead, (R, L) at LOOKAHEAD metres, can be met with comfortable braking (1.5 m/s^2)."""
    reachable = np.sqrt(limit_ahead**2 + 2 * 1.5 * LOOKAHEAD[None]).min(axis=1)
    return np.minimum(np.minimum(v0, limit_here), reachable)


def _nearest_obstacles(rows: np.ndarray, ahead: np.ndarray, pos: np.ndarray, head: np.ndarray, v: np.ndarray,
                       shape: dict) -> Tuple[np.ndarray, np.ndarray]:
    """Gap (m, bumper to bumper) to, and speed of, the nearest obstacle in each agent's path corridor: (R,), (R,).

    Oncoming vehicles pass by; everything else in the corridor (ahead, crossing, people, static objects) blocks.
    Only agents that can reach the corridor (within the look-ahead plus both half sizes) are tested, pairwise;
    the nearest of equal gaps is the lowest agent index. No obstacle: gap inf, speed 0.
    rows: (R,) the drivers; ahead: (R, L, 2) their path points LOOKAHEAD metres ahead; pos, head, v: (A,) every
    agent's position (m), heading (rad) and speed (m/s).
    """
    width, length = shape["width"], shape["length"]
    bound = LOOKAHEAD[-1] + 0.5 * width[rows, None] + shape["reach"][None] + 1.15  # (R, A) metres, + a margin
    offset = pos[None] - pos[rows, None]  # (R, A, 2)
    forward = np.stack([np.cos(head[rows]), np.sin(head[rows])], axis=-1)  # (R, 2)
    in_front = np.einsum("rad,rd->ra", offset, forward) > 0
    rel = head[None] - head[rows, None]  # (R, A)
    oncoming = (np.cos(rel) < -0.2) & shape["moving"][None]
    distance = np.sqrt(offset[..., 0] ** 2 + offset[..., 1] ** 2)  # (R, A); what np.linalg.norm sums, in its order
    candidate = (distance < bound) & in_front & ~oncoming
    candidate[np.arange(len(rows)), rows] = False
    r, a = np.nonzero(candidate)  # pairs (P,) that may block: driver row, agent
    me, rel = rows[r], rel[r, a]
    ahead = ahead.astype(np.float32)  # (R, L, 2): the points of each driver's path LOOKAHEAD metres ahead
    pos32 = pos.astype(np.float32)
    dx = ahead[r, :, 0] - pos32[a, None, 0]  # (P, L)
    dy = ahead[r, :, 1] - pos32[a, None, 1]
    d2 = dx * dx + dy * dy
    closest = d2.argmin(axis=1)  # (P,)
    lateral = np.sqrt(d2[np.arange(len(r)), closest]).astype(np.float64)
    across = 0.5 * (np.abs(length[a] * np.sin(rel)) + np.abs(width[a] * np.cos(rel)))
    blocking = lateral < 0.5 * width[me] + across + 0.15
    hit = np.flatnonzero(blocking)
    pair_gap = LOOKAHEAD[closest[hit]] - 0.5 * (length[me[hit]] + length[a[hit]])
    order = np.lexsort((a[hit], pair_gap, r[hit]))  # by driver, then gap, then agent
    first = order[np.concatenate([[True], np.diff(r[hit][order]) != 0])] if len(order) else order
    gap, lead_v = np.full(len(rows), np.inf), np.zeros(len(rows))
    gap[r[hit][first]], lead_v[r[hit][first]] = pair_gap[first], v[a[hit][first]]
    return gap, lead_v


def _red_lights(stops: StopTable, green: np.ndarray, s: np.ndarray, v: np.ndarray, length: np.ndarray,
                gap: np.ndarray, lead_v: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """The obstacle gaps (R,), shortened to the next stop line when its light is red and the agent can still stop.

    The next stop line is the first of an agent's stops whose line lies -0.5..60 m ahead of its front bumper.
    green: (R, K) from stops.green; s, v, length: (R,) arc length (m), speed (m/s) and length (m) of the agents.
    """
    to_line = stops.s - (s + 0.5 * length)[:, None]  # (R, K)
    window = (-0.5 < to_line) & (to_line < 60.0)
    rows, first = np.arange(len(s)), window.argmax(axis=1)
    line = to_line[rows, first]
    stop = window[rows, first] & ~green[rows, first] & (line > v**2 / (2 * 5.0)) & (line < gap)
    return np.where(stop, np.maximum(line, 0.05), gap), np.where(stop, 0.0, lead_v)


def _waiting(crossings: StopTable, green: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(W,) bool: pedestrians standing at a crossing (within 0.3 m before it) whose walk light is not green."""
    at_kerb = (s[:, None] <= crossings.s) & (crossings.s < s[:, None] + 0.3)
    return (at_kerb & ~green).any(axis=1)


def _idm(v: np.ndarray, v0: np.ndarray, gap: np.ndarray, lead_v: np.ndarray) -> np.ndarray:
    """Intelligent Driver Model accelerations (m/s^2), clipped to [-6, IDM_ACCEL]; arrays of one shape."""
    free = 1.0 - (v / np.maximum(v0, 0.1)) ** 4
    desired = IDM_MIN_GAP + v * IDM_HEADWAY + v * (v - lead_v) / (2 * np.sqrt(IDM_ACCEL * IDM_BRAKE))
    interaction = np.where(np.isfinite(gap), (np.maximum(desired, 0.0) / np.maximum(gap, 0.1)) ** 2, 0.0)
    return np.clip(IDM_ACCEL * (free - interaction), -6.0, IDM_ACCEL)
