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


def steering_wheel_angle(curvature: np.ndarray | float) -> np.ndarray:
    """Steering-wheel angle (rad, positive = left) for path curvatures (1/m, any shape), bicycle model."""
    return STEERING_RATIO * np.arctan(WHEELBASE * np.asarray(curvature, np.float64))


def can_messages(scene, t_start_us: int, route_xy: np.ndarray) -> Dict[str, object]:
    """All CAN bus messages of `scene` (a synthetic Scene) from 0.5 s before its first keyframe to 0.5 s after the last.

    t_start_us: absolute time (µs) of the scene's first keyframe; route_xy: (n, 2) the ego's planned route.
    """
    out: Dict[str, object] = {}
    odom = 0.0
    for name, rate in RATES.items():
        times = np.arange(-0.5, scene.duration + 0.5 + 1e-9, 1.0 / rate)
        utimes = (t_start_us + np.round(times * 1e6).astype(np.int64)).tolist()
        out[name] = _MAKERS[name](_EgoSignals.of(scene, times), utimes)
    speeds = np.array([m["vehicle_speed"] for m in out["vehicle_monitor"]]) / 3.6
    for m, v in zip(out["zoe_veh_info"], np.interp(
            [m["utime"] for m in out["zoe_veh_info"]], [m["utime"] for m in out["vehicle_monitor"]], speeds)):
        odom += v / RATES["zoe_veh_info"]
        m["odom"] = round(odom * 100.0, 2)  # centimetres
    out["route"] = [[round(float(x), 3), round(float(y), 3)] for x, y in route_xy]
    out["meta"] = _meta(out)
    return out


class _EgoSignals:
    """The ego's motion at N message times, as lists of Python floats (vehicle frame, SI units)."""

    def __init__(self, translation: np.ndarray, rotation: np.ndarray, state: Dict[str, np.ndarray]):
        speed, accel, yaw_rate = state["speed"], state["accel"], state["yaw_rate"]
        steer = steering_wheel_angle(state["curvature"])
        throttle = np.minimum(np.maximum(0.0, accel) / 2.0 * 100.0 + np.where(speed > 0.5, 8.0, 0.0), 100.0)
        self.translation, self.rotation = translation.tolist(), rotation.tolist()
        self.speed, self.accel, self.yaw_rate = speed.tolist(), accel.tolist(), yaw_rate.tolist()
        self.yaw_rate_deg = np.rad2deg(yaw_rate).tolist()
        self.lateral = (speed * yaw_rate).tolist()  # centripetal acceleration, m/s^2
        self.steer, self.steer_deg = steer.tolist(), np.rad2deg(steer).tolist()
        self.throttle = throttle.tolist()  # percent
        self.brake = np.minimum(np.maximum(0.0, -accel) / 6.0 * 100.0, 100.0).tolist()  # percent
        self.wheel_rpm = (speed / (2 * np.pi * WHEEL_RADIUS) * 60.0).tolist()
        self.torque = (40.0 * np.maximum(accel, 0.0)).tolist()

    @staticmethod
    def of(scene, times: np.ndarray) -> "_EgoSignals":
        return _EgoSignals(*scene.ego_poses(times), scene.ego_states(times))


def _pose(e: _EgoSignals, utimes: List[int]) -> List[dict]:
    return [{"utime": u, "pos": e.translation[k], "orientation": e.rotation[k],
             "accel": [e.accel[k], e.lateral[k], GRAVITY], "rotation_rate": [0.0, 0.0, e.yaw_rate[k]],
             "vel": [e.speed[k], 0.0, 0.0]} for k, u in enumerate(utimes)]


def _ms_imu(e: _EgoSignals, utimes: List[int]) -> List[dict]:
    return [{"utime": u, "linear_accel": [e.accel[k], e.lateral[k], GRAVITY], "q": e.rotation[k],
             "rotation_rate": [0.0, 0.0, e.yaw_rate[k]]} for k, u in enumerate(utimes)]


def _steer(e: _EgoSignals, utimes: List[int]) -> List[dict]:
    return [{"utime": u, "value": e.steer[k]} for k, u in enumerate(utimes)]


def _zoesensors(e: _EgoSignals, utimes: List[int]) -> List[dict]:
    return [{"utime": u, "brake_sensor": e.brake[k] / 100.0, "steering_sensor": e.steer[k],
             "throttle_sensor": e.throttle[k] / 100.0} for k, u in enumerate(utimes)]


def _zoe_veh_info(e: _EgoSignals, utimes: List[int]) -> List[dict]:
    return [{"utime": u, "FL_wheel_speed": e.wheel_rpm[k], "FR_wheel_speed": e.wheel_rpm[k],
             "RL_wheel_speed": e.wheel_rpm[k], "RR_wheel_speed": e.wheel_rpm[k], "left_solar": 0.0,
             "right_solar": 0.0, "longitudinal_accel": e.accel[k], "transversal_accel": e.lateral[k],
             "meanEffTorque": e.torque[k], "odom": 0.0, "odom_speed": e.speed[k] * 3.6, "pedal_cc": e.throttle[k],
             "regen": 0.0, "requestedTorqueAfterProc": e.torque[k], "steer_corrected": e.steer_deg[k],
             "steer_offset_can": 0.0, "steer_raw": e.steer_deg[k]} for k, u in enumerate(utimes)]


def _vehicle_monitor(e: _EgoSignals, utimes: List[int]) -> List[dict]:
    return [{"utime": u, "available_distance": 120, "battery_level": 80, "brake": e.brake[k],
             "brake_switch": 2 if e.brake[k] > 1.0 else 1, "gear_position": 7 if e.speed[k] > 0.05 else 0,
             "left_signal": 0, "right_signal": 0, "rear_left_rpm": e.wheel_rpm[k], "rear_right_rpm": e.wheel_rpm[k],
             "steering": e.steer_deg[k], "steering_speed": 0.0, "throttle": e.throttle[k],
             "vehicle_speed": e.speed[k] * 3.6, "yaw_rate": e.yaw_rate_deg[k]}
            for k, u in enumerate(utimes)]


_MAKERS: Dict[str, Callable[[_EgoSignals, List[int]], List[dict]]] = {
    "pose": _pose, "ms_imu": _ms_imu, "steeranglefeedback": _steer, "zoesensors": _zoesensors,
    "zoe_veh_info": _zoe_veh_info, "vehicle_monitor": _vehicle_monitor}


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
