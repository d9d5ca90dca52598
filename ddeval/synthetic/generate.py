"""`ddeval make-synthetic`: write a procedural world as a nuScenes release (tables, sensors, maps, CAN bus).

Output layout (as nuScenes; VERSION is v1.0-mini or v1.0-trainval, from the preset):
    DIR/VERSION/*.json             the 13 tables (streamed to disk scene by scene)
    DIR/samples/CAM_*/*.jpg        keyframe images (not with images=False: their sample_data records stay)
    DIR/samples/LIDAR_TOP/*.pcd.bin  keyframe lidar (float32 x 5)
    DIR/sweeps/LIDAR_TOP/*.pcd.bin intermediate lidar sweeps
    DIR/maps/<token>.png           semantic priors;  DIR/maps/expansion/<location>.json  vector maps (v1.3)
    DIR/can_bus/<scene>_<message>.json
Everything is written under a temporary folder and renamed at the end, so a failed run leaves nothing behind.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from functools import lru_cache
from typing import Dict, Iterator, List, Optional, Sequence, Tuple


from ddeval.synthetic import rig as rig_mod
from ddeval.synthetic.city import LOCATIONS, City, build_city
from ddeval.synthetic.map_expansion import city_to_map_json, semantic_prior_mask
from ddeval.synthetic.presets import MINI_SCENES, PRESETS, Preset  # noqa: F401  (re-exported)
from ddeval.synthetic.scene import SceneSpec, drive_scene
from ddeval.synthetic.tables import EncodedScene, TableWriter, attribute_table, category_table, visibility_table
from ddeval.argtypes import check_output_folder, integer, non_negative_int, positive_int
from ddeval.fileio import atomic_write_json
from ddeval.errors import InputError, OutputExistsError
from ddeval.vocab import COMMANDS
from ddeval.synthetic.sensors import RecordOptions
from ddeval.synthetic.tokens import token

log = logging.getLogger(__name__)
VERSIONS = ("v1.0-mini", "v1.0-trainval")
TURN_PLANS = (("left", "right"), ("right", "left"))


def make_synthetic(out: str, preset: "str | Preset" = "mini", seed: int = 0, image_size: Tuple[int, int] = (1600, 900),
                   overwrite: bool = False, workers: int = 2, progress: bool = True, images: bool = True,
                   scenes: Optional[Sequence[str]] = None, version: Optional[str] = None,
                   sweeps: Optional[int] = None) -> Dict:
    """Generate the dataset into `out`; returns a summary dict (counts, time, command mix).

    images: False leaves out the camera JPEGs (their sample_data records are still written). scenes: names of the
    preset's scenes to write (None: all); each is the same as in a run with all scenes. version: the version
    folder (default: the preset's). sweeps: lidar sweeps between keyframes (default: the preset's).
    """
    chosen = _preset(preset)
    version = version or chosen.version
    indices = chosen.indices(scenes)
    options = _record_options(chosen, image_size, images, sweeps)
    if version not in VERSIONS:
        raise InputError("--version", f"one of {', '.join(VERSIONS)}", repr(version))
    out = os.path.abspath(out)
    check_output_folder(out, "--out")
    if os.path.exists(out) and not overwrite:
        raise OutputExistsError(out)
    started = time.time()
    tmp = f"{out}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        summary = _generate(tmp, version, chosen, indices, seed, options, workers, progress)
        if os.path.exists(out):
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    from ddeval.data.summary import dataset_summary

    summary.update(dataset_summary(out, version))  # counted again by the devkit, as a user would
    summary.update(path=out, preset=preset if isinstance(preset, str) else "custom", seed=seed,
                   seconds=round(time.time() - started, 1),
                   size_mb=round(_folder_size(out) / 1e6, 1))
    atomic_write_json(os.path.join(out, "synthetic_summary.json"), summary, indent=2)
    return summary


def _preset(preset: "str | Preset") -> Preset:
    if isinstance(preset, str) and preset not in PRESETS:
        raise InputError("--preset", f"one of {sorted(PRESETS)}", repr(preset))
    return PRESETS[preset] if isinstance(preset, str) else preset


def _record_options(preset: Preset, image_size: Tuple[int, int], images: bool, sweeps: Optional[int]) -> RecordOptions:
    """The checked recording options; sweeps None: the preset's."""
    width, height = image_size
    if not (64 <= width <= 4096 and 64 <= height <= 4096):
        raise InputError("--image-size", "W H between 64 and 4096 pixels", f"{width} {height}")
    if sweeps is not None and sweeps < 0:
        raise InputError("--sweeps", "an integer >= 0", repr(sweeps))
    return RecordOptions((int(width), int(height)), preset.sweeps if sweeps is None else sweeps, images)


def _generate(root: str, version: str, preset: Preset, indices: List[int], seed: int, options: RecordOptions,
              workers: int, progress: bool) -> Dict:
    """Write scenes `indices` of `preset` under `root`: maps first, then each scene's files and records as it
    comes (tables streamed, so memory holds a few scenes at a time), then the small tables."""
    folders = ["samples/" + c for c in rig_mod.channels()] + ["sweeps/LIDAR_TOP", "maps/expansion", "can_bus", version]
    for sub in folders:
        os.makedirs(os.path.join(root, sub), exist_ok=True)
    map_tokens = _write_maps(root, seed)
    jobs = [(root, seed, scene_spec(preset, k, seed), preset.log_slot(k), options, preset.min_turn_share)
            for k in indices]
    writer = TableWriter(os.path.join(root, version))
    commands: List[str] = []
    n_images = 0
    try:
        for scene in _run_jobs(jobs, workers, progress):
            writer.add(scene)
            commands += scene.commands
            n_images += scene.n_images
    except BaseException:
        writer.abort()
        raise
    writer.close(_small_tables(writer.logs, map_tokens))
    return {"scenes": writer.counts["scene"], "samples": writer.counts["sample"],
            "sample_annotations": writer.counts["sample_annotation"], "instances": writer.counts["instance"],
            "images": n_images, "sweeps": options.sweeps,
            "command_mix": {name: round(commands.count(name) / max(len(commands), 1), 3) for name in COMMANDS}}


def _small_tables(logs: List[dict], map_tokens: Dict[str, str]) -> Dict[str, List[dict]]:
    """The tables that do not grow with the scenes: map (with each location's logs), vocabularies, sensors."""
    return {
        "map": [{"token": map_tokens[loc], "log_tokens": [lg["token"] for lg in logs if lg["location"] == loc],
                 "category": "semantic_prior", "filename": f"maps/{map_tokens[loc]}.png"} for loc in LOCATIONS],
        "category": category_table(), "attribute": attribute_table(), "visibility": visibility_table(),
        "sensor": [{"token": token("sensor", c), "channel": c, "modality": "lidar" if c == rig_mod.LIDAR else "camera"}
                   for c in rig_mod.channels()],
    }


def _write_maps(root: str, seed: int) -> Dict[str, str]:
    tokens = {}
    for location in LOCATIONS:
        expansion, prior = _map_files(location, seed)
        with open(os.path.join(root, "maps", "expansion", f"{location}.json"), "w") as f:
            f.write(expansion)
        tokens[location] = token("map", location, seed)
        with open(os.path.join(root, "maps", f"{tokens[location]}.png"), "wb") as f:
            f.write(prior)
    return tokens


@lru_cache(maxsize=8)
def _map_files(location: str, seed: int) -> Tuple[str, bytes]:
    """The map-expansion JSON text and the semantic-prior PNG of a city, made once per process (0.9 s a location:
    a second dataset of the same seed in one process, as in the tests, writes the same maps again)."""
    import cv2

    city = _city(location, seed)
    ok, png = cv2.imencode(".png", semantic_prior_mask(city))
    if not ok:
        raise RuntimeError(f"cv2 could not encode the semantic prior of {location} as PNG")
    return json.dumps(city_to_map_json(city)), png.tobytes()  # dumps: the C encoder (dump streams in Python)


def _run_jobs(jobs, workers: int, progress: bool) -> Iterator[EncodedScene]:
    """Each job's encoded scene, in job order, as soon as it is done (a pool of `workers` processes)."""
    from tqdm import tqdm

    bar = tqdm(total=sum(j[2].n_keyframes for j in jobs), unit="keyframe", desc="make-synthetic", disable=not progress)
    try:
        if workers <= 1:
            for job in jobs:
                yield _scene_job(job)
                bar.update(job[2].n_keyframes)
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                for job, result in zip(jobs, pool.map(_scene_job, jobs)):
                    yield result
                    bar.update(job[2].n_keyframes)
    finally:
        bar.close()


def scene_spec(preset: Preset, index: int, seed: int) -> SceneSpec:
    """The spec of scene `index` of a preset: its name, location, length, manoeuvre plan and seed."""
    name, location, n = preset.scenes[index]
    return SceneSpec(name, location, n, TURN_PLANS[index % len(TURN_PLANS)], seed * 1000 + index)


def scene_world(preset: "str | Preset", scene_name: str, seed: int = 0):
    """(city, scene) exactly as `make_synthetic` simulated them, e.g. to re-render a camera in a test."""
    preset = PRESETS[preset] if isinstance(preset, str) else preset
    index = [s[0] for s in preset.scenes].index(scene_name)
    spec = scene_spec(preset, index, seed)
    city = _city(spec.location, seed)
    return city, drive_scene(city, spec, preset.min_turn_share)


@lru_cache(maxsize=8)
def _city(location: str, seed: int) -> City:
    """The city of a location and world seed, built once per process."""
    return build_city(location, seed)


@lru_cache(maxsize=8)
def _ground(location: str, seed: int):
    """The city's ground prepared for the camera renderer, once per process."""
    from ddeval.synthetic.camera import prepare_ground

    return prepare_ground(_city(location, seed).layers)


def _scene_job(job) -> EncodedScene:
    from ddeval.synthetic.sensors import record_scene

    root, seed, spec, log_slot, options, min_turn_share = job
    city = _city(spec.location, seed)
    ground = _ground(spec.location, seed) if options.images else None
    return record_scene(root, city, drive_scene(city, spec, min_turn_share), log_slot, options, ground).encode()


def _folder_size(path: str) -> int:
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, files in os.walk(path) for f in files)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `ddeval make-synthetic`."""
    p.add_argument("--out", required=True, help="folder to write the dataset to (a nuScenes dataroot)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="mini",
                   help="mini: the 10 v1.0-mini scenes, ~40 keyframes each; trainval: the 850 v1.0-trainval scenes "
                        "(34,149 keyframes; use with --no-images); tiny: 2 short scenes for tests")
    # defaults set on the parser (not the option), so that the help shows the wording below and no "(default: None)"
    p.set_defaults(version=None, images=True, sweeps=None, scenes=None)
    p.add_argument("--version", choices=VERSIONS, default=argparse.SUPPRESS,
                   help="version folder and devkit version (default: the preset's, v1.0-mini or v1.0-trainval)")
    p.add_argument("--no-images", dest="images", action="store_false", default=argparse.SUPPRESS,
                   help="leave out the camera JPEGs (every table, sample_data record, lidar file, map and CAN bus "
                        "file is still written); enough for create-data, kmeans, score and the image-free baselines")
    p.add_argument("--sweeps", type=non_negative_int, default=argparse.SUPPRESS,
                   help="LIDAR_TOP sweeps between keyframes (default 1); 0 halves the lidar time and disk (no ddeval "
                        "command reads sweep files; infos then list the earlier keyframes as sweeps)")
    p.add_argument("--scenes", nargs="+", metavar="NAME", default=argparse.SUPPRESS,
                   help="write only these scenes of the preset (each as in a full run), e.g. scene-0001 scene-0003")
    p.add_argument("--seed", type=integer, default=0, help="world seed; the same seed gives the same files")
    p.add_argument("--image-size", nargs=2, type=positive_int, metavar=("W", "H"), default=[1600, 900],
                   help="camera image size in pixels (intrinsics are scaled to it)")
    p.add_argument("--workers", type=positive_int, default=2, help="processes, one scene each")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")


def run(args: argparse.Namespace) -> int:
    from ddeval.data.summary import format_summary

    summary = make_synthetic(args.out, args.preset, args.seed, tuple(args.image_size), args.overwrite,
                             args.workers, progress=not args.quiet, images=args.images, scenes=args.scenes,
                             version=args.version, sweeps=args.sweeps)
    print(format_summary(summary))
    return 0
