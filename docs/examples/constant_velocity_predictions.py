"""A planner that is not ddeval's, written as a user would: constant velocity from the ego's past motion, saved as a
ddeval predictions file by hand (docs/predictions.md), with the nuScenes devkit and json only (no ddeval import).

    python docs/examples/constant_velocity_predictions.py --dataroot data/synthetic-mini --out cv_val.json
    python docs/examples/constant_velocity_predictions.py --dataroot data/synthetic-mini --out cv5_val.json \
        --speeds 0.6 0.8 1.0 1.2 1.4      # + 5 candidates: the velocity scaled, scored by closeness to 1
    ddeval score --pred cv_val.json --gt work/demo/infos --out cv_score
    ddeval visualize --pred cv_val.json --gt work/demo/infos --worst 5 --by collision --out cv_worst

Per keyframe of the val split: the LIDAR_TOP pose now and at the previous keyframe (the past only, never the GT
future) give the ego velocity; the plan is that velocity held for 3 s, 6 waypoints 0.5 s apart, in the current
keyframe's LIDAR_TOP frame (x right, y forward, metres). A scene's first keyframe has no past: it plans standing
still. The file has plans only (no detections: the other parts are optional); with ``--speeds`` it also has
candidates (the plan with its velocity scaled by each factor) and their scores (exp(-(factor - 1)^2 / 0.08)), so
that the multi-mode metrics (min-over-K L2, diversity D) score it too.
"""
from __future__ import annotations

import argparse
import json
import os

import numpy as np
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.splits import create_splits_scenes
from pyquaternion import Quaternion

DT, STEPS = 0.5, 6


def lidar_pose(nusc: NuScenes, sample: dict) -> np.ndarray:
    """4 x 4 LIDAR_TOP -> global of a keyframe."""
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    out = np.eye(4)
    ego = nusc.get("ego_pose", sd["ego_pose_token"])
    sensor = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    for rec in (ego, sensor):
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = Quaternion(rec["rotation"]).rotation_matrix, rec["translation"]
        out = out @ m
    return out


def plan(nusc: NuScenes, sample: dict) -> list:
    """6 waypoints of the velocity since the previous keyframe, in this keyframe's lidar frame."""
    if not sample["prev"]:
        return [[0.0, 0.0]] * STEPS
    prev = nusc.get("sample", sample["prev"])
    now = lidar_pose(nusc, sample)
    prev_xyz = np.linalg.inv(now) @ np.append(lidar_pose(nusc, prev)[:3, 3], 1.0)
    seconds = (sample["timestamp"] - prev["timestamp"]) * 1e-6
    velocity = -prev_xyz[:2] / seconds  # m/s in the current lidar frame
    return [(velocity * DT * (t + 1)).tolist() for t in range(STEPS)]


def candidates(plan_xy: list, speeds: list) -> dict:
    """The plan scaled by each speed factor, and a score per candidate (highest at factor 1)."""
    base = np.asarray(plan_xy)
    return {"candidates": [(base * f).tolist() for f in speeds],
            "scores": [float(np.exp(-(f - 1.0) ** 2 / 0.08)) for f in speeds]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataroot", required=True)
    p.add_argument("--version", default="v1.0-mini")
    p.add_argument("--split", default="mini_val", help="a nuScenes split name (mini_val, val)")
    p.add_argument("--out", required=True)
    p.add_argument("--speeds", type=float, nargs="+", default=None, help="speed factors of the candidates")
    p.add_argument("--model", default="my_constant_velocity", help="the name the tables show")
    args = p.parse_args()
    nusc = NuScenes(version=args.version, dataroot=args.dataroot, verbose=False)
    scenes = set(create_splits_scenes()[args.split])
    results = {}
    for s in nusc.sample:
        if nusc.get("scene", s["scene_token"])["name"] in scenes:
            results[s["token"]] = {"plan": plan(nusc, s)}
            if args.speeds:
                results[s["token"]].update(candidates(results[s["token"]]["plan"], args.speeds))
    meta = {"schema": "ddeval.predictions", "schema_version": 1, "frame": "lidar", "dt": DT, "horizon": STEPS,
            "motion_horizon": 12, "model": args.model, "checkpoint": None, "config": None,
            "inputs": {"camera": False, "ego_status": True, "command": False, "command_source": "none"}}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    tmp = args.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump({"meta": meta, "results": results}, f)
    os.replace(tmp, args.out)
    print(f"wrote {args.out}: {len(results)} samples")


if __name__ == "__main__":
    main()
