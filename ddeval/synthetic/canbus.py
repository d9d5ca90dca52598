"""CAN bus expansion files of one scene (`can_bus/<scene>_<message>.json`), consistent with the simulated ego motion.

Vehicle frame: x forward, y left, z up. pose at 50 Hz, ms_imu / steeranglefeedback / zoesensors / zoe_veh_info at
100 Hz, vehicle_monitor at 2 Hz, plus the derived `route` (baseline route, global x/y) and `meta` (statistics).
"""
from __future__ import annotations

from typing import Callable, Dict, List

import numpy as np

GRAVITY = 9.81
WHEELBASE = 2.588  # Renault Zoe, metres
STEERING_RATIO = 14.0  # steering-wheel angle / road-wheel angle
WHEEL_RADIUS = 0.31  # metres

RATES = {"pose": 50.0, "ms_imu": 100.0, "steeranglefeedback": 100.0, "zoesensors": 100.0, "zoe_veh_info": 100.0,
         "vehicle_monitor": 2.0}


def steering_wheel_angle(curvature: float) -> float:
    """Steering-wheel angle (rad, positive = left) for a path curvature (1/m), bicycle model."""
    return float(STEERING_RATIO * np.arctan(WHEELBASE * curvature))


def can_messages(scene, t_start_us: int, route_xy: np.ndarray) -> Dict[str, object]:
    """All CAN bus messages of `scene` (a synthetic Scene) from 0.5 s before its first keyframe to 0.5 s after the last.

    t_start_us: absolute time (µs) of the scene's first keyframe; route_xy: (n, 2) the ego's planned route.
    """
    out: Dict[str, object] = {}
    odom = 0.0
    for name, rate in RATES.items():
        times = np.arange(-0.5, scene.duration + 0.5 + 1e-9, 1.0 / rate)
        make = _MAKERS[name]
        out[name] = [make(scene, float(t), int(t_start_us + round(t * 1e6))) for t in times]
    speeds = np.array([m["vehicle_speed"] for m in out["vehicle_monitor"]]) / 3.6
    for m, v in zip(out["zoe_veh_info"], np.interp(
            [m["utime"] for m in out["zoe_veh_info"]], [m["utime"] for m in out["vehicle_monitor"]], speeds)):
        odom += v / RATES["zoe_veh_info"]
        m["odom"] = round(odom * 100.0, 2)  # centimetres
    out["route"] = [[round(float(x), 3), round(float(y), 3)] for x, y in route_xy]
    out["meta"] = _meta(out)
    return out


def _pose(scene, t: float, utime: int) -> dict:
    translation, rotation = scene.ego_pose(t)
    st = scene.ego_state(t)
    return {"utime": utime, "pos": [float(v) for v in translation], "orientation": [float(v) for v in rotation],
            "accel": [st["accel"], st["speed"] * st["yaw_rate"], GRAVITY],
            "rotation_rate": [0.0, 0.0, st["yaw_rate"]], "vel": [st["speed"], 0.0, 0.0]}


def _ms_imu(scene, t: float, utime: int) -> dict:
    _, rotation = scene.ego_pose(t)
    st = scene.ego_state(t)
    return {"utime": utime, "linear_accel": [st["accel"], st["speed"] * st["yaw_rate"], GRAVITY],
            "q": [float(v) for v in rotation], "rotation_rate": [0.0, 0.0, st["yaw_rate"]]}


def _steer(scene, t: float, utime: int) -> dict:
    return {"utime": utime, "value": steering_wheel_angle(scene.ego_state(t)["curvature"])}


def _pedals(st: dict) -> tuple:
    throttle = max(0.0, st["accel"]) / 2.0 * 100.0 + (8.0 if st["speed"] > 0.5 else 0.0)
    brake = max(0.0, -st["accel"]) / 6.0 * 100.0
    return min(throttle, 100.0), min(brake, 100.0)


def _zoesensors(scene, t: float, utime: int) -> dict:
    st = scene.ego_state(t)
    throttle, brake = _pedals(st)
    return {"utime": utime, "brake_sensor": brake / 100.0, "steering_sensor": steering_wheel_angle(st["curvature"]),
            "throttle_sensor": throttle / 100.0}


def _zoe_veh_info(scene, t: float, utime: int) -> dict:
    st = scene.ego_state(t)
    rpm = st["speed"] / (2 * np.pi * WHEEL_RADIUS) * 60.0
    steer = np.rad2deg(steering_wheel_angle(st["curvature"]))
    return {"utime": utime, "FL_wheel_speed": rpm, "FR_wheel_speed": rpm, "RL_wheel_speed": rpm,
            "RR_wheel_speed": rpm, "left_solar": 0.0, "right_solar": 0.0, "longitudinal_accel": st["accel"],
            "transversal_accel": st["speed"] * st["yaw_rate"], "meanEffTorque": 40.0 * max(st["accel"], 0.0),
            "odom": 0.0, "odom_speed": st["speed"] * 3.6, "pedal_cc": _pedals(st)[0], "regen": 0.0,
            "requestedTorqueAfterProc": 40.0 * max(st["accel"], 0.0), "steer_corrected": steer,
            "steer_offset_can": 0.0, "steer_raw": steer}


def _vehicle_monitor(scene, t: float, utime: int) -> dict:
    st = scene.ego_state(t)
    throttle, brake = _pedals(st)
    return {"utime": utime, "available_distance": 120, "battery_level": 80, "brake": brake,
            "brake_switch": 2 if brake > 1.0 else 1, "gear_position": 7 if st["speed"] > 0.05 else 0,
            "left_signal": 0, "right_signal": 0, "rear_left_rpm": st["speed"] / (2 * np.pi * WHEEL_RADIUS) * 60,
            "rear_right_rpm": st["speed"] / (2 * np.pi * WHEEL_RADIUS) * 60,
            "steering": float(np.rad2deg(steering_wheel_angle(st["curvature"]))), "steering_speed": 0.0,
            "throttle": throttle, "vehicle_speed": st["speed"] * 3.6, "yaw_rate": float(np.rad2deg(st["yaw_rate"]))}


_MAKERS: Dict[str, Callable] = {"pose": _pose, "ms_imu": _ms_imu, "steeranglefeedback": _steer,
                                "zoesensors": _zoesensors, "zoe_veh_info": _zoe_veh_info,
                                "vehicle_monitor": _vehicle_monitor}


def _meta(messages: Dict[str, object]) -> dict:
    """Per message type: count, frequency and min/max/mean of every scalar or vector field."""
    meta = {}
    for name, rate in RATES.items():
        msgs: List[dict] = messages[name]
        stats = {}
        for key in msgs[0]:
            if key == "utime":
                continue
            values = np.array([m[key] for m in msgs], dtype=np.float64)
            stats[key] = {"min": np.atleast_1d(values.min(axis=0)).tolist(),
                          "max": np.atleast_1d(values.max(axis=0)).tolist(),
                          "mean": np.atleast_1d(values.mean(axis=0)).tolist()}
        meta[name] = {"message_count": len(msgs), "message_freq": rate, "var_stats": stats}
    return meta
