"""`ddeval make-synthetic`: write a procedural world as a nuScenes v1.0-mini release (tables, sensors, maps, CAN bus).

Output layout (as nuScenes):
    DIR/v1.0-mini/*.json           the 13 tables
    DIR/samples/CAM_*/*.jpg        keyframe images;  DIR/samples/LIDAR_TOP/*.pcd.bin  keyframe lidar (float32 x 5)
    DIR/sweeps/LIDAR_TOP/*.pcd.bin intermediate lidar sweeps
    DIR/maps/<token>.png           semantic priors;  DIR/maps/expansion/<location>.json  vector maps (v1.3)
    DIR/can_bus/<scene>_<message>.json
Everything is written under a temporary folder and renamed at the end, so a failed run leaves nothing behind.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Dict, List, Tuple


from ddeval.synthetic import rig as rig_mod
from ddeval.synthetic.city import LOCATIONS, build_city
from ddeval.synthetic.map_expansion import city_to_map_json, semantic_prior_mask
from ddeval.synthetic.scene import SceneSpec, drive_scene
from ddeval.synthetic.tables import SceneTables, attribute_table, category_table, visibility_table
from ddeval.argtypes import check_output_folder, integer, positive_int
from ddeval.fileio import atomic_write_json
from ddeval.errors import InputError, OutputExistsError

log = logging.getLogger(__name__)
VERSION = "v1.0-mini"

# The ten scenes of the real v1.0-mini, with their locations and keyframe counts (323 train + 81 val samples).
MINI_SCENES = (
    ("scene-0061", "singapore-onenorth", 39), ("scene-0103", "boston-seaport", 40),
    ("scene-0553", "boston-seaport", 41), ("scene-0655", "boston-seaport", 41),
    ("scene-0757", "boston-seaport", 41), ("scene-0796", "singapore-queenstown", 40),
    ("scene-0916", "singapore-queenstown", 41), ("scene-1077", "singapore-hollandvillage", 41),
    ("scene-1094", "singapore-hollandvillage", 40), ("scene-1100", "singapore-hollandvillage", 40),
)
TURN_PLANS = (("left", "right"), ("right", "left"))


@dataclass(frozen=True)
class Preset:
    """Which scenes (name, location, keyframes) and how many lidar sweeps between keyframes."""

    scenes: Tuple[Tuple[str, str, int], ...]
    sweeps: int
    min_turn_share: float = 0.0  # re-draw a scene until left and right each cover this share of its keyframes


PRESETS: Dict[str, Preset] = {
    "mini": Preset(MINI_SCENES, sweeps=1, min_turn_share=0.15),
    # one mini_train and one mini_val scene, small enough for unit tests
    "tiny": Preset((("scene-0061", "singapore-onenorth", 10), ("scene-0103", "boston-seaport", 10)), sweeps=1),
}


def token(*key) -> str:
    """A deterministic 32-hex-digit token, like nuScenes' own."""
    return hashlib.md5(repr(key).encode()).hexdigest()


def make_synthetic(out: str, preset: "str | Preset" = "mini", seed: int = 0, image_size: Tuple[int, int] = (1600, 900),
                   overwrite: bool = False, workers: int = 2, progress: bool = True) -> Dict:
    """Generate the dataset into `out`; returns a summary dict (counts, time, command mix)."""
    if isinstance(preset, str) and preset not in PRESETS:
        raise InputError("--preset", f"one of {sorted(PRESETS)}", repr(preset))
    chosen = PRESETS[preset] if isinstance(preset, str) else preset
    width, height = image_size
    if not (64 <= width <= 4096 and 64 <= height <= 4096):
        raise InputError("--image-size", "W H between 64 and 4096 pixels", f"{width} {height}")
    out = os.path.abspath(out)
    check_output_folder(out, "--out")
    if os.path.exists(out) and not overwrite:
        raise OutputExistsError(out)
    started = time.time()
    tmp = f"{out}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        summary = _generate(tmp, chosen, seed, image_size, workers, progress)
        if os.path.exists(out):
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    from ddeval.data.summary import dataset_summary

    summary.update(dataset_summary(out, VERSION))  # counted again by the devkit, as a user would
    summary.update(path=out, preset=preset if isinstance(preset, str) else "custom", seed=seed,
                   seconds=round(time.time() - started, 1),
                   size_mb=round(_folder_size(out) / 1e6, 1))
    atomic_write_json(os.path.join(out, "synthetic_summary.json"), summary, indent=2)
    return summary


def _generate(root: str, preset: Preset, seed: int, image_size, workers: int, progress: bool) -> Dict:
    folders = ["samples/" + c for c in rig_mod.channels()] + ["sweeps/LIDAR_TOP", "maps/expansion", "can_bus", VERSION]
    for sub in folders:
        os.makedirs(os.path.join(root, sub), exist_ok=True)
    map_tokens = _write_maps(root, seed)
    jobs = [(root, scene_spec(preset, k, seed), k, image_size, preset.sweeps, preset.min_turn_share)
            for k in range(len(preset.scenes))]
    results = _run_jobs(jobs, workers, progress)
    tables = SceneTables.merge(results)
    tables.map = [{"token": map_tokens[loc], "log_tokens": [lg["token"] for lg in tables.log if lg["location"] == loc],
                   "category": "semantic_prior", "filename": f"maps/{map_tokens[loc]}.png"} for loc in LOCATIONS]
    tables.category = category_table()
    tables.attribute = attribute_table()
    tables.visibility = visibility_table()
    tables.sensor = [{"token": token("sensor", c), "channel": c,
                      "modality": "lidar" if c == rig_mod.LIDAR else "camera"} for c in rig_mod.channels()]
    tables.finalize_instances()
    tables.write(os.path.join(root, VERSION))
    commands = [c for r in results for c in r.commands]
    return {"scenes": len(results), "samples": len(tables.sample), "sample_annotations": len(tables.sample_annotation),
            "instances": len(tables.instance), "images": sum(r.n_images for r in results),
            "command_mix": {name: round(commands.count(name) / max(len(commands), 1), 3)
                            for name in ("right", "left", "straight")}}


def _write_maps(root: str, seed: int) -> Dict[str, str]:
    import cv2

    tokens = {}
    for location in LOCATIONS:
        city = build_city(location, seed)
        with open(os.path.join(root, "maps", "expansion", f"{location}.json"), "w") as f:
            json.dump(city_to_map_json(city), f)
        tokens[location] = token("map", location, seed)
        cv2.imwrite(os.path.join(root, "maps", f"{tokens[location]}.png"), semantic_prior_mask(city))
    return tokens


def _run_jobs(jobs, workers: int, progress: bool) -> List["SceneTables"]:
    from tqdm import tqdm

    bar = tqdm(total=sum(j[1].n_keyframes for j in jobs), unit="keyframe", desc="make-synthetic", disable=not progress)
    results = []
    if workers <= 1:
        for job in jobs:
            results.append(_scene_job(job))
            bar.update(job[1].n_keyframes)
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for job, result in zip(jobs, pool.map(_scene_job, jobs)):
                results.append(result)
                bar.update(job[1].n_keyframes)
    bar.close()
    return results


def scene_spec(preset: Preset, index: int, seed: int) -> SceneSpec:
    """The spec of scene `index` of a preset: its name, location, length, manoeuvre plan and seed."""
    name, location, n = preset.scenes[index]
    return SceneSpec(name, location, n, TURN_PLANS[index % len(TURN_PLANS)], seed * 1000 + index)


def scene_world(preset: "str | Preset", scene_name: str, seed: int = 0):
    """(city, scene) exactly as `make_synthetic` simulated them, e.g. to re-render a camera in a test."""
    preset = PRESETS[preset] if isinstance(preset, str) else preset
    index = [s[0] for s in preset.scenes].index(scene_name)
    spec = scene_spec(preset, index, seed)
    city = build_city(spec.location, seed)
    return city, drive_scene(city, spec, preset.min_turn_share)


def _scene_job(job) -> "SceneTables":
    from ddeval.synthetic.sensors import record_scene

    root, spec, index, image_size, sweeps, min_turn_share = job
    city = build_city(spec.location, spec.seed // 1000)
    return record_scene(root, city, drive_scene(city, spec, min_turn_share), index, image_size, sweeps)


def _folder_size(path: str) -> int:
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, files in os.walk(path) for f in files)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `ddeval make-synthetic`."""
    p.add_argument("--out", required=True, help="folder to write the dataset to (a nuScenes dataroot)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="mini",
                   help="mini: the 10 v1.0-mini scenes, ~40 keyframes each; tiny: 2 short scenes for tests")
    p.add_argument("--seed", type=integer, default=0, help="world seed; the same seed gives the same files")
    p.add_argument("--image-size", nargs=2, type=positive_int, metavar=("W", "H"), default=[1600, 900],
                   help="camera image size in pixels (intrinsics are scaled to it)")
    p.add_argument("--workers", type=positive_int, default=2, help="processes, one scene each")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")


def run(args: argparse.Namespace) -> int:
    from ddeval.data.summary import format_summary

    summary = make_synthetic(args.out, args.preset, args.seed, tuple(args.image_size), args.overwrite,
                             args.workers, progress=not args.quiet)
    print(format_summary(summary))
    return 0
