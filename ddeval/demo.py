"""`ddeval demo` / `make demo`: the main job on the synthetic dataset (for now: generate, summarise, preview)."""
from __future__ import annotations

import argparse
import json
import logging
import os

from ddeval.argtypes import integer, positive_int
from ddeval.data.summary import dataset_summary, format_summary

log = logging.getLogger(__name__)


def run_demo(data: str, preset: str, out: str, seed: int, workers: int, progress: bool = True) -> int:
    """Generate the synthetic dataset into `data` if it is not there, print its summary, write preview pictures."""
    from nuscenes.nuscenes import NuScenes

    from ddeval.viz.preview import bev_preview, camera_mosaic

    if not os.path.isdir(os.path.join(data, "v1.0-mini")):
        from ddeval.data.synthetic.generate import make_synthetic

        log.info("no dataset at %s: generating the synthetic '%s' preset (seed %d)", data, preset, seed)
        make_synthetic(data, preset, seed, workers=workers, progress=progress)
    summary = dataset_summary(data, "v1.0-mini")
    print(format_summary(summary))
    os.makedirs(out, exist_ok=True)
    nusc = NuScenes(version="v1.0-mini", dataroot=data, verbose=False)
    scene = nusc.scene[0]
    keyframe = min(10, scene["nbr_samples"] - 1)
    sample = scene["first_sample_token"]
    for _ in range(keyframe):
        sample = nusc.get("sample", sample)["next"]
    cams = camera_mosaic(nusc, sample, os.path.join(out, "cameras.png"))
    bev = bev_preview(nusc, scene["token"], os.path.join(out, "bev.png"), sample_index=keyframe)
    with open(os.path.join(out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    print(f"preview           {cams}\n                  {bev}")
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `ddeval demo`."""
    p.add_argument("--data", default="data/synthetic-mini", help="dataset folder; generated there if absent")
    p.add_argument("--preset", choices=["mini", "tiny"], default="mini", help="preset used when generating")
    p.add_argument("--out", default="work/demo", help="folder for the demo's pictures and reports")
    p.add_argument("--seed", type=integer, default=0, help="world seed when generating")
    p.add_argument("--workers", type=positive_int, default=2, help="processes when generating")


def run(args: argparse.Namespace) -> int:
    return run_demo(args.data, args.preset, args.out, args.seed, args.workers, progress=not args.quiet)
