"""A summary of any nuScenes-format dataroot (real or synthetic), read through the devkit: counts, splits, commands."""
from __future__ import annotations

import os
from collections import Counter
from typing import Dict, List

import numpy as np

from ddeval.data.infos import driving_commands
from ddeval.geometry import transform_matrix
from ddeval.vocab import COMMANDS

def lidar_poses(nusc, scene: dict) -> List[np.ndarray]:
    """LIDAR_TOP -> global (4, 4) of every keyframe of `scene`, in time order."""
    out, token = [], scene["first_sample_token"]
    while token:
        sample = nusc.get("sample", token)
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        out.append(transform_matrix(pose["translation"], pose["rotation"])
                   @ transform_matrix(cs["translation"], cs["rotation"]))
        token = sample["next"]
    return out


def dataset_summary(dataroot: str, version: str = "v1.0-mini") -> Dict:
    """Counts per table and split, and the driving-command mix of the keyframes."""
    from nuscenes.nuscenes import NuScenes
    from nuscenes.utils.splits import create_splits_scenes

    nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
    splits = create_splits_scenes()
    names = ("mini_train", "mini_val") if version.endswith("mini") else ("train", "val")
    per_split = {}
    commands: List[str] = []
    for scene in nusc.scene:
        split = next((s for s in names if scene["name"] in splits[s]), "other")
        per_split[split] = per_split.get(split, 0) + scene["nbr_samples"]
        commands += driving_commands(lidar_poses(nusc, scene))
    counts = Counter(commands)
    return {
        "dataroot": os.path.abspath(dataroot), "version": version, "scenes": len(nusc.scene),
        "samples": len(nusc.sample), "samples_per_split": per_split,
        "sample_annotations": len(nusc.sample_annotation), "instances": len(nusc.instance),
        "locations": sorted({log["location"] for log in nusc.log}),
        "command_mix": {c: round(counts[c] / max(len(commands), 1), 3) for c in COMMANDS},
    }


def format_summary(summary: Dict) -> str:
    """Human-readable lines of a summary dict (from `dataset_summary` or `make_synthetic`)."""
    lines = [f"dataset   {summary.get('dataroot', summary.get('path'))} ({summary.get('version', 'v1.0-mini')})"]
    for key in ("preset", "seed", "scenes", "samples", "samples_per_split", "sample_annotations", "instances",
                "images", "locations", "size_mb", "seconds"):
        if key in summary:
            lines.append(f"{key:<18}{summary[key]}")
    mix = summary.get("command_mix", {})
    if mix:
        lines.append("command mix       " + ", ".join(f"{k} {100 * v:.1f}%" for k, v in mix.items()))
    return "\n".join(lines)
