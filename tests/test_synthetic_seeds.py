"""The synthetic world over many seeds: every mini scene's draw and drive (everything short of rendering) is sound.

Default (8 seeds; 4-5 s of CPU a seed on a loaded 2-core machine): every mini scene is drawn (city, ego route,
traffic, lights: `draw_agents`) for world seeds 0..DRAW_SEEDS-1 (8: 80 scene draws; 40 seeds until the suite had to
fit 6 minutes, 16 until 2026-12-24, when `DDEVAL_DRAW_SEEDS=40` passed by hand) and simulated over the first 0.5 s
of its warm-up; scenes missing each kind of agent simulate and record; and the scene that used to crash is driven
in full. A full drive costs about 2 s a scene, too much for the default.
By hand, a broad sweep: `DDEVAL_DRAW_SEEDS=300` draws more seeds, and `DDEVAL_DRIVE_SEEDS=60` also drives every
mini scene in full (`scene_world`, the generator's own path: re-draws, the whole simulation, commands, CAN bus) for
seeds 0..59 (about 2 s per scene on one core) and checks each seed's command mix (each command at least 15 % of the
mini keyframes; in the default suite until 2026-12-24 for seed 0, 23-33 s a run; the default suite checks the
re-draw rule on scripted draws, `test_synthetic_dataset.py`).
"""
from __future__ import annotations

import dataclasses
import json
import os
from functools import lru_cache

import numpy as np
import pytest

from ddeval.synthetic.canbus import can_messages
from ddeval.synthetic.city import City, build_city
from ddeval.synthetic.generate import PRESETS, scene_spec, scene_world
from ddeval.synthetic.scene import Scene, draw_agents
from ddeval.synthetic.traffic import SIM_DT, SIZES, WARMUP, Agent, Signals, Trajectories, simulate
from ddeval.vocab import COMMANDS

DRAW_SEEDS = int(os.environ.get("DDEVAL_DRAW_SEEDS", "8"))
DRIVE_SEEDS = int(os.environ.get("DDEVAL_DRIVE_SEEDS", "0"))
KINDS = ("vehicle", "cyclist", "pedestrian", "static")
MINI = PRESETS["mini"]


@lru_cache(maxsize=4)
def _city(location: str, seed: int) -> City:
    return build_city(location, seed)


def _check_draw(agents: list[Agent], signals: Signals, city: City, duration: float) -> None:
    """The ego and its plan exist; every agent is complete and finite; the lights cover every intersection."""
    ego = agents[0]
    assert ego.is_ego and ego.kind == "vehicle" and ego.route is not None
    assert len(ego.route.stops) >= 2, "the ego's manoeuvre plan reaches at least two intersections"
    assert ego.s0 + ego.v0 * (WARMUP + duration) <= ego.route.s[-1], "the ego's route outlasts the scene"
    assert [a.id for a in agents] == list(range(len(agents)))
    assert sum(a.is_ego for a in agents) == 1
    for a in agents:
        assert a.kind in KINDS and (a.category in SIZES or a.is_ego), a.category
        assert a.wlh.shape == (3,) and np.isfinite(a.wlh).all() and (a.wlh > 0).all()
        assert np.isfinite([a.s0, a.v0]).all() and a.v0 >= 0
        if a.kind == "static":
            assert a.route is None and np.isfinite(a.static_pose).all() and len(a.static_pose) == 3
            continue
        r = a.route
        assert r.points.ndim == 2 and r.points.shape[1] == 2 and len(r.points) >= 2
        assert r.s.shape == r.speed_limit.shape == (len(r.points),)
        assert np.isfinite(r.points).all() and (np.diff(r.s) > 0).all() and (r.speed_limit > 0).all()
        assert all(np.isfinite(s) and node in city.intersections for s, node, *_ in r.stops)
        assert all(node in city.intersections for _, node, _ in a.waits_at)
    assert set(signals.index) == set(city.intersections) and np.isfinite(signals.offsets).all()


def _check_traj(traj: Trajectories, n_agents: int) -> None:
    """Arrays of one shape per agent and step, finite, time strictly increasing in SIM_DT steps, speeds >= 0."""
    steps = len(traj.times)
    assert traj.xy.shape == (n_agents, steps, 2)
    assert traj.yaw.shape == traj.speed.shape == traj.accel.shape == (n_agents, steps)
    assert np.allclose(np.diff(traj.times), SIM_DT)
    for array in (traj.xy, traj.yaw, traj.speed, traj.accel):
        assert np.isfinite(array).all()
    assert (traj.speed >= 0).all()


def _check_scene(scene: Scene) -> None:
    """A full drive: trajectories, keyframe poses and commands, the annotated objects and the CAN bus messages."""
    spec = scene.spec
    _check_traj(scene.traj, len(scene.agents))
    key_times = 0.5 * np.arange(spec.n_keyframes)
    translation, rotation = scene.ego_poses(key_times)
    assert translation.shape == (spec.n_keyframes, 3) and rotation.shape == (spec.n_keyframes, 4)
    assert np.isfinite(translation).all() and np.allclose(np.linalg.norm(rotation, axis=1), 1.0)
    commands = scene.keyframe_commands()
    assert len(commands) == spec.n_keyframes and set(commands) <= set(COMMANDS)
    for t in key_times:
        objects = scene.objects_at(float(t))
        m = len(objects)
        assert objects.center.shape == objects.wlh.shape == (m, 3) and objects.yaw.shape == objects.ids.shape == (m,)
        assert len(objects.category) == m and 0 not in objects.ids and len(set(objects.ids.tolist())) == m
        assert np.isfinite(objects.center).all() and np.isfinite(objects.yaw).all()
    messages = can_messages(scene, 1_500_000_000_000_000, scene.agents[0].route.points[::10])
    for name in ("pose", "ms_imu", "steeranglefeedback", "zoesensors", "zoe_veh_info", "vehicle_monitor"):
        utimes = np.array([m["utime"] for m in messages[name]])
        assert len(utimes) and (np.diff(utimes) > 0).all(), name
        assert np.isfinite([v for m in messages[name] for v in _numbers(m)]).all(), name


def _numbers(message: dict) -> list:
    return [x for v in message.values() for x in (v if isinstance(v, list) else [v])]


@pytest.mark.parametrize("seed", range(DRAW_SEEDS))
def test_every_mini_scene_draws_and_starts_simulating(seed):
    for index in range(len(MINI.scenes)):
        spec = scene_spec(MINI, index, seed)
        city = _city(spec.location, seed)
        agents, signals = draw_agents(city, spec)
        _check_draw(agents, signals, city, 0.5 * spec.n_keyframes)
        _check_traj(simulate(agents, -WARMUP + 0.5, signals), len(agents))


def test_simulation_without_any_kind_of_agent():
    """The ego alone, and scenes missing each other kind of agent, simulate (seed 11's scene-0757 had no cones)."""
    spec = scene_spec(MINI, 4, 11)
    city = _city(spec.location, 11)
    agents, signals = draw_agents(city, spec)
    for missing in KINDS:
        kept = [a for a in agents if a.is_ego or a.kind != missing]
        _check_traj(simulate(kept, -WARMUP + 1.0, signals), len(kept))
    _check_traj(simulate(agents[:1], -WARMUP + 1.0, signals), 1)


@pytest.mark.parametrize("images", [True, False])
def test_a_scene_without_traffic_records(tmp_path, images):
    """The ego alone on the map: sensors, annotations (none), instances (none) and the table files still work."""
    from ddeval.synthetic.presets import LogSlot
    from ddeval.synthetic.rig import channels
    from ddeval.synthetic.sensors import RecordOptions, record_scene
    from ddeval.synthetic.tables import TableWriter

    spec = dataclasses.replace(scene_spec(MINI, 4, 11), n_keyframes=2)
    city = _city(spec.location, 11)
    agents, signals = draw_agents(city, spec)
    scene = Scene(spec, agents[:1], simulate(agents[:1], 1.0, signals), {})
    for sub in [f"samples/{c}" for c in channels()] + ["sweeps/LIDAR_TOP", "can_bus"]:
        os.makedirs(tmp_path / sub)
    tables = record_scene(str(tmp_path), city, scene, LogSlot(0, 0, spec.name), RecordOptions((160, 90), 1, images))
    assert tables.sample_annotation == [] and tables.instance == [] and len(tables.sample) == 2
    assert len(tables.sample_data) == 2 * len(channels()) + 1 and tables.n_images == (12 if images else 0)
    writer = TableWriter(str(tmp_path / "v1.0-mini"))
    writer.add(tables.encode())
    writer.close({})
    with open(tmp_path / "v1.0-mini" / "sample_annotation.json") as f:
        assert json.load(f) == []
    with open(tmp_path / "v1.0-mini" / "sample_data.json") as f:
        assert len(json.load(f)) == len(tables.sample_data)


def test_seed_11_scene_0757_drives():
    """The scene that crashed `make-synthetic --seed 11` (one of its re-draws has no static objects) drives."""
    _check_scene(scene_world("mini", "scene-0757", seed=11)[1])


@pytest.mark.skipif(DRIVE_SEEDS == 0, reason="broad sweep by hand: DDEVAL_DRIVE_SEEDS=N")
@pytest.mark.parametrize("seed", range(DRIVE_SEEDS))
def test_every_mini_scene_drives(seed):
    """Every mini scene drives in full, and each command covers at least 15 % of the preset's 404 keyframes."""
    commands = []
    for name, _, _ in MINI.scenes:
        scene = scene_world("mini", name, seed)[1]
        _check_scene(scene)
        commands += scene.keyframe_commands()
    assert len(commands) == 404
    for name in COMMANDS:
        assert commands.count(name) / len(commands) >= 0.15, (name, commands.count(name))
