"""One synthetic scene: the ego's drive and the traffic around it, simulated, and queried at sensor times.

Times are seconds from the scene's first keyframe; positions global (map frame) metres; the ego pose is the
rear axle on the ground (z = 0) as in nuScenes, the ego box centre lies EGO_CENTER_AHEAD m ahead of it.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Dict, List, Sequence, Tuple

import numpy as np

from ddeval.synthetic.city import LANE_WIDTH, SIDEWALK_WIDTH, City
from ddeval.synthetic.primitives import Cuboids
from ddeval.synthetic.traffic import (
    SIZES, WARMUP, Agent, Signals, Route, Trajectories, ego_lane_plan, lane_sequence_route, make_route,
    random_lane_walk, simulate,
)
from ddeval.geometry import quat_from_yaw

EGO_WLH = np.array([1.73, 4.08, 1.56])  # Renault Zoe, as the nuScenes ego
EGO_CENTER_AHEAD = 1.3  # metres from the rear axle to the ego box centre
ANNOTATION_RANGE = 65.0  # objects farther than this from the ego are not annotated


@dataclass(frozen=True)
class SceneSpec:
    """What to generate: name (scene-NNNN), location, number of keyframes, ego manoeuvres, seed."""

    name: str
    location: str
    n_keyframes: int
    turns: Tuple[str, ...]
    seed: int


@dataclass
class Scene:
    spec: SceneSpec
    agents: List[Agent]  # index 0 is the ego
    traj: Trajectories
    signal_offsets: Dict[Tuple[int, int], float]

    @property
    def duration(self) -> float:
        return 0.5 * (self.spec.n_keyframes - 1)

    def ego_pose(self, t: float) -> Tuple[np.ndarray, np.ndarray]:
        """Rear-axle translation (3,) and rotation [w, x, y, z] of the ego at time t."""
        translation, rotation = self.ego_poses(np.array([t]))
        return translation[0], rotation[0]

    def ego_poses(self, times: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Rear-axle translations (N, 3) and rotations [w, x, y, z] (N, 4) of the ego at times (N,) s."""
        xy, yaw, _ = self.traj.track(0, times)
        rear = xy - EGO_CENTER_AHEAD * np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)
        return np.concatenate([rear, np.zeros((len(rear), 1))], axis=1), quat_from_yaw(yaw)

    def ego_state(self, t: float) -> Dict[str, float]:
        """Speed (m/s), acceleration (m/s^2), yaw rate (rad/s) and path curvature (1/m) of the ego at time t."""
        return {key: float(value[0]) for key, value in self.ego_states(np.array([t])).items()}

    def ego_states(self, times: np.ndarray) -> Dict[str, np.ndarray]:
        """Speed (m/s), acceleration (m/s^2), yaw rate (rad/s) and path curvature (1/m) of the ego, (N,) each, at
        the simulation steps nearest to times (N,) s (yaw rate from the steps either side)."""
        dt = self.traj.times[1] - self.traj.times[0]
        k = np.clip((np.asarray(times, np.float64) - self.traj.times[0]) / dt, 1, len(self.traj.times) - 2)
        i = np.round(k).astype(np.int64)
        yaw = np.unwrap(self.traj.yaw[0, i[:, None] + np.arange(-1, 2)], axis=1)
        yaw_rate = (yaw[:, 2] - yaw[:, 0]) / (2 * dt)
        speed = self.traj.speed[0, i]
        moving = speed > 0.3
        return {"speed": speed, "accel": self.traj.accel[0, i], "yaw_rate": yaw_rate,
                "curvature": np.where(moving, yaw_rate / np.where(moving, speed, 1.0), 0.0)}

    def objects_at(self, t: float, max_range: float = ANNOTATION_RANGE) -> Cuboids:
        """Every non-ego agent within `max_range` of the ego at time t, as cuboids (box centre z = h / 2)."""
        xy, yaw, _ = self.traj.at(t)
        near = np.linalg.norm(xy - xy[0], axis=1) <= max_range
        near[0] = False
        idx = np.flatnonzero(near)
        wlh = np.array([self.agents[i].wlh for i in idx]).reshape(-1, 3)
        center = np.concatenate([xy[idx], wlh[:, 2:3] / 2], axis=1)
        return Cuboids(center, wlh, yaw[idx], [self.agents[i].category for i in idx], idx.astype(np.int64))

    def speeds_at(self, t: float, ids: np.ndarray) -> np.ndarray:
        return self.traj.at(t)[2][ids]

    def keyframe_commands(self) -> List[str]:
        """Driving command of each keyframe from the simulated ego motion (nominal LIDAR_TOP mount, no jitter)."""
        from ddeval.data.infos import driving_commands
        from ddeval.synthetic.rig import LIDAR_ROTATION, LIDAR_TRANSLATION
        from ddeval.geometry import transform_matrix

        lidar2ego = transform_matrix(LIDAR_TRANSLATION, LIDAR_ROTATION)
        poses = [transform_matrix(*self.ego_pose(0.5 * k)) @ lidar2ego for k in range(self.spec.n_keyframes)]
        return driving_commands(poses)


def drive_scene(city: City, spec: SceneSpec, min_share: float = 0.0, attempts: int = 8) -> Scene:
    """The scene of `spec`, re-drawn (deterministically) until its ego turns both left and right often enough.

    Traffic and lights can keep the ego from driving its whole manoeuvre plan; to keep the mini preset's command
    mix balanced, a scene is accepted when 'left' and 'right' each cover at least `min_share` of its keyframes.
    The attempt seeds are derived from spec.seed; after `attempts` the most balanced draw is kept.
    """
    best, best_share = None, -1.0
    for attempt in range(attempts):
        scene = build_scene(city, dataclasses.replace(spec, seed=spec.seed + 100_003 * attempt))
        commands = scene.keyframe_commands()
        share = min(commands.count("left"), commands.count("right")) / len(commands)
        if share > best_share:
            best, best_share = scene, share
        if share >= min_share:  # min_share 0: the first draw
            break
    return best


def build_scene(city: City, spec: SceneSpec) -> Scene:
    """Place the ego and the traffic, then simulate them over the scene."""
    agents, signals = draw_agents(city, spec)
    traj = simulate(agents, 0.5 * (spec.n_keyframes - 1) + 0.5, signals)
    return Scene(spec, agents, traj, dict(zip(signals.index, signals.offsets.tolist())))


def draw_agents(city: City, spec: SceneSpec) -> Tuple[List[Agent], Signals]:
    """Everything random about a scene, short of simulating it: the ego and its route, the traffic, the lights.

    Agent 0 is the ego; any other kind of agent may be absent from a draw.
    """
    rng = np.random.default_rng(spec.seed)
    duration = 0.5 * (spec.n_keyframes - 1) + 0.5
    ego = _make_ego(city, spec, rng, duration)
    agents = [ego]
    _add_leader(agents, ego, rng)
    _add_vehicles(city, agents, rng, duration)
    _add_cyclists(city, agents, rng, duration)
    _add_pedestrians(city, agents, rng, ego)
    _add_static(city, agents, rng, ego)
    for k, agent in enumerate(agents):
        agent.id = k
    offsets = {key: float(rng.uniform(0, 60)) for key in city.intersections}
    waits = {1: float(rng.uniform(1.5, 4.0))} if rng.random() < 0.25 else {}  # sometimes a red light to wait at
    return agents, Signals(offsets, ego.route.stops, waits)


def _make_ego(city: City, spec: SceneSpec, rng: np.random.Generator, duration: float) -> Agent:
    """The ego on a two-lane road; it goes straight through the first intersection (during the warm-up) and
    reaches the second, where its first planned manoeuvre happens, a few seconds into the scene."""
    two_lane = [p for p in city.paths.values() if p.kind == "lane" and p.lanes_total == 2 and len(p.outgoing)]
    v0 = float(rng.uniform(8.0, 11.0))
    plan = ["straight", *spec.turns]
    best, best_score = None, -1
    for _ in range(200):  # a start from which the whole manoeuvre plan can be driven
        start = two_lane[int(rng.integers(len(two_lane)))]
        route, tokens = ego_lane_plan(city, start.token, plan, v0 * (duration + WARMUP) + 250.0, rng)
        done = [city.paths[t].turn for t in tokens if city.paths[t].kind == "connector"]
        score = next((k for k, (a, b) in enumerate(zip(plan, done)) if a != b), min(len(plan), len(done)))
        if len(route.stops) >= 2 and score > best_score:
            best, best_score = route, score
        if best_score == len(plan):
            break
    route = best
    lead_in = float(rng.uniform(5.0, 20.0))  # metres before the second stop line at t = 0
    s0 = max(0.0, route.stops[1][0] - lead_in - 0.85 * v0 * WARMUP)
    return Agent(0, "vehicle.ego", EGO_WLH.copy(), "vehicle", route, s0=s0, v0=v0, is_ego=True)


def _size(category: str, rng: np.random.Generator) -> np.ndarray:
    mean, spread = SIZES[category]
    return np.maximum(np.array(mean) + rng.normal(0, 1, 3) * np.array(spread), 0.2)


def _add_leader(agents: List[Agent], ego: Agent, rng: np.random.Generator) -> None:
    """A slower car ahead of the ego on the ego's own route: the ego has to follow and brake."""
    if rng.random() < 0.6:
        agents.append(Agent(-1, "vehicle.car", _size("vehicle.car", rng), "vehicle", ego.route,
                            s0=ego.s0 + rng.uniform(18.0, 35.0), v0=float(rng.uniform(7.0, 9.5))))


def _add_vehicles(city: City, agents: List[Agent], rng: np.random.Generator, duration: float, count: int = 44) -> None:
    ego_xy = agents[0].route.position(agents[0].s0)
    lanes = [p for p in city.paths.values() if p.kind == "lane" and
             np.linalg.norm(p.points.mean(axis=0) - ego_xy) < 180.0]
    if not lanes:
        return
    categories = (["vehicle.car"] * 14 + ["vehicle.truck"] * 2
                  + ["vehicle.bus.rigid", "vehicle.motorcycle", "vehicle.construction", "vehicle.trailer"])
    placed = np.array([agents[k].route.position(agents[k].s0) for k in range(len(agents))])  # (P, 2) metres
    ego = agents[0]
    ego_ahead = ego.route.position(ego.s0 + np.arange(0.0, 300.0, 2.0))  # keep the ego's own way clear
    for _ in range(count * 3):
        if sum(a.kind == "vehicle" for a in agents) >= count:
            break
        lane = lanes[int(rng.integers(len(lanes)))]
        s0 = float(rng.uniform(0, max(1.0, len(lane.points) * 0.5 - 5)))
        pos = lane.points[min(int(s0 * 2), len(lane.points) - 1)]
        if np.sqrt(np.square(placed - pos).sum(axis=1)).min() < 14.0:
            continue
        if np.min(np.linalg.norm(ego_ahead - pos, axis=1)) < 2.5:
            continue
        category = categories[int(rng.integers(len(categories)))]
        heavy = any(word in category for word in ("bus", "truck", "trailer", "construction"))
        v0 = float(rng.uniform(6.0, 9.0)) if heavy else float(rng.uniform(7.0, 12.0))
        seq = random_lane_walk(city, lane.token, v0 * (duration + WARMUP) + 100.0 + s0, rng)
        route = lane_sequence_route(city, seq)
        agents.append(Agent(-1, category, _size(category, rng), "vehicle", route, s0=s0, v0=v0))
        placed = np.vstack([placed, pos])


def _offset_route(route: Route, offset: float) -> Route:
    """The route shifted sideways by `offset` metres (positive = to the right of travel)."""
    d = np.gradient(route.points, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
    right = np.stack([d[:, 1], -d[:, 0]], axis=1)
    return make_route(route.points + offset * right, route.stops)


def _add_cyclists(city: City, agents: List[Agent], rng: np.random.Generator, duration: float) -> None:
    ego_xy = agents[0].route.position(agents[0].s0)
    curb_lanes = [p for p in city.paths.values() if p.kind == "lane" and p.lane_index == p.lanes_total - 1
                  and np.linalg.norm(p.points.mean(axis=0) - ego_xy) < 120.0]
    side = -1.0 if city.keep_left else 1.0  # towards the curb
    for _ in range(int(rng.integers(2, 6)) if curb_lanes else 0):
        lane = curb_lanes[int(rng.integers(len(curb_lanes)))]
        if rng.random() < 0.3:  # motorcycles ride in the lane, with the traffic
            v0 = float(rng.uniform(7.0, 11.0))
            seq = random_lane_walk(city, lane.token, v0 * (duration + WARMUP) + 80.0, rng)
            agents.append(Agent(-1, "vehicle.motorcycle", _size("vehicle.motorcycle", rng), "vehicle",
                                lane_sequence_route(city, seq), s0=float(rng.uniform(0, 60)), v0=v0))
            continue
        v0 = float(rng.uniform(3.5, 6.0))
        seq = random_lane_walk(city, lane.token, v0 * (duration + WARMUP) + 80.0, rng)
        wlh = _size("vehicle.bicycle", rng)
        # at the curb edge of the lane, just clear of a car's corridor (cars pass close by)
        offset = 0.5 * EGO_WLH[0] + 0.5 * wlh[0] + 0.2
        route = _offset_route(lane_sequence_route(city, seq), side * offset)
        agents.append(Agent(-1, "vehicle.bicycle", wlh, "cyclist", route, s0=float(rng.uniform(0, 60)), v0=v0))


def _block_sides(city: City, i: int, j: int) -> Tuple[float, float, float, float]:
    """Curb rectangle (x0, y0, x1, y1) of block (i, j)."""
    x0 = city.xs[i] + city.lanes_ns[i] * LANE_WIDTH
    x1 = city.xs[i + 1] - city.lanes_ns[i + 1] * LANE_WIDTH
    y0 = city.ys[j] + city.lanes_ew[j] * LANE_WIDTH
    y1 = city.ys[j + 1] - city.lanes_ew[j + 1] * LANE_WIDTH
    return x0, y0, x1, y1


def _pedestrian_route(city: City, rng: np.random.Generator, near: np.ndarray) -> Tuple[Route, list]:
    """A walk along a block's sidewalk that crosses the next road at its zebra crossing, then walks on."""
    nx, ny = len(city.xs) - 1, len(city.ys) - 1
    centres = np.array([[(city.xs[i] + city.xs[i + 1]) / 2, (city.ys[j] + city.ys[j + 1]) / 2]
                        for i in range(nx) for j in range(ny)])
    order = np.argsort(np.linalg.norm(centres - near, axis=1))
    k = int(order[int(rng.integers(min(4, len(order))))])
    i, j = divmod(k, ny)
    x0, y0, x1, y1 = _block_sides(city, i, j)
    inset = SIDEWALK_WIDTH * 0.4 + rng.uniform(0, 0.6)
    walk_east = rng.random() < 0.5
    on_north = rng.random() < 0.5
    y_walk = y1 - inset if on_north else y0 + inset
    waits = []
    if walk_east and i + 1 < nx:
        node = (i + 1, j + 1) if on_north else (i + 1, j)
        inter = city.intersections[node]
        y_cross = inter.center[1] + (-1 if on_north else 1) * (inter.half_y + 2.0)
        x_far = city.xs[i + 1] + city.lanes_ns[i + 1] * LANE_WIDTH + inset
        pts = [(x0 + inset + rng.uniform(0, (x1 - x0) * 0.6), y_walk), (x1 - inset, y_walk), (x1 - inset, y_cross),
               (x_far, y_cross), (x_far, y_walk), (x_far + 60.0, y_walk)]
        route = make_route(_densify(np.array(pts)))
        waits.append((float(_arc_at(route, pts[2])), node, "EW"))
    else:
        direction = 1.0 if walk_east else -1.0
        x_start = x0 + inset + rng.uniform(0.2, 0.8) * (x1 - x0 - 2 * inset)
        pts = [(x_start, y_walk), (np.clip(x_start + direction * 60.0, x0 + inset, x1 - inset), y_walk)]
        route = make_route(_densify(np.array(pts)))
    return route, waits


def _densify(points: np.ndarray, step: float = 0.5) -> np.ndarray:
    out = [points[:1]]
    for a, b in zip(points[:-1], points[1:]):
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / step)) + 1)
        t = np.linspace(0, 1, n)[1:, None]
        out.append(a * (1 - t) + b * t)
    return np.concatenate(out)


def _arc_at(route: Route, point: Sequence[float]) -> float:
    return float(route.s[int(np.argmin(np.linalg.norm(route.points - np.asarray(point), axis=1)))]) - 0.2


def _add_pedestrians(city: City, agents: List[Agent], rng: np.random.Generator, ego: Agent) -> None:
    near = ego.route.position(ego.s0 + 60.0)
    for _ in range(int(rng.integers(20, 32))):
        route, waits = _pedestrian_route(city, rng, near)
        category = "human.pedestrian.adult" if rng.random() < 0.85 else "human.pedestrian.child"
        standing = rng.random() < 0.15
        agents.append(Agent(-1, category, _size(category, rng), "pedestrian", route, s0=0.0,
                            v0=0.0 if standing else float(rng.uniform(1.0, 1.6)), waits_at=waits))
    if rng.random() < 0.6:  # a jaywalker crossing the ego's road ahead of it
        s_cross = ego.s0 + 0.85 * WARMUP * ego.v0 + rng.uniform(30.0, 45.0)
        p = ego.route.position(s_cross)
        h = float(ego.route.heading(s_cross))
        right = np.array([np.sin(h), -np.cos(h)])
        start, end = p + right * 9.0, p - right * 9.0
        route = make_route(_densify(np.stack([start, end])))
        agents.append(Agent(-1, "human.pedestrian.adult", _size("human.pedestrian.adult", rng), "pedestrian",
                            route, s0=-WARMUP * 1.3 + float(rng.uniform(0.5, 2.5)) * 1.3, v0=1.3))


def _curb_distance(city: City, point: np.ndarray, direction: np.ndarray) -> float:
    """Metres from `point` along the unit `direction` to the edge of the drivable surface (0.25 m steps)."""
    steps = np.arange(0.0, 15.0, 0.25)
    probes = point[None] + steps[:, None] * direction[None]
    inside = city.drivable_contains(probes)
    outside = np.flatnonzero(~inside)
    return float(steps[outside[0]]) if len(outside) else 15.0


def _add_static(city: City, agents: List[Agent], rng: np.random.Generator, ego: Agent) -> None:
    """Cones and barriers on the sidewalk next to the curb along the ego's way, and parked construction vehicles
    in the blocks behind the sidewalk."""
    curb_side = -1.0 if city.keep_left else 1.0
    parked = 0
    for _ in range(int(rng.integers(14, 24))):
        s = ego.s0 + WARMUP * ego.v0 * 0.6 + rng.uniform(0, 120.0)
        p = ego.route.position(s)
        h = float(ego.route.heading(s))
        if abs(np.sin(float(ego.route.heading(s + 8.0)) - float(ego.route.heading(s - 8.0)))) > 0.05:
            continue  # only beside straight stretches
        right = np.array([np.sin(h), -np.cos(h)]) * curb_side
        curb = _curb_distance(city, p, right)
        if parked < 2 and rng.random() < 0.2:
            category, lateral, yaw = "vehicle.construction", curb + SIDEWALK_WIDTH + rng.uniform(2.5, 4.0), h
            parked += 1
        else:
            category = "movable_object.trafficcone" if rng.random() < 0.65 else "movable_object.barrier"
            lateral = curb + rng.uniform(0.5, 1.5)
            # a barrier's long side (its width) runs along the curb
            yaw = h + np.pi / 2 if category == "movable_object.barrier" else float(rng.uniform(-np.pi, np.pi))
        pos = p + right * lateral
        agents.append(Agent(-1, category, _size(category, rng), "static", None, static_pose=(pos[0], pos[1], yaw)))
