"""`ddeval demo` / `make demo`: the whole evaluation path on the synthetic dataset, as a user would run it.

Steps (each is a `ddeval` command, printed before it runs; finished steps are skipped on a second run):
synthetic data (if absent) -> summary + previews -> create-data -> kmeans (plan, motion) -> three sensor-free
baselines (constant velocity, GT oracle, the ego-status MLP trained with `ddeval train`) -> DiffusionDrive (w/ ego
status) trained on the ground-truth-perception track (`configs/gt_track/diffusiondrive_ego.py`, `DEMO_ITERATIONS`
iterations: the path, not the converged recipe) -> score under every protocol -> compare table under two protocols
-> `ddeval visualize` of DiffusionDrive's predictions: BEV pictures of its best and worst samples and a video of the
first val scene, under OUT/pictures/. A GT cache of another format version is re-created (``--overwrite``), scores
older than the GT cache are recomputed from the existing predictions, and pictures older than their predictions
are redrawn.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import shlex
from typing import List, Optional, Sequence

from ddeval.argtypes import check_output_folder, integer, positive_int
from ddeval.errors import InputError
from ddeval.fileio import atomic_write_json, atomic_write_text
from ddeval.data.summary import dataset_summary, format_summary

log = logging.getLogger(__name__)
BASELINES = ("constant_velocity", "gt_oracle", "ego_mlp")
#: The planner the demo ends in (a configs/gt_track/ file) and its training length in the demo: about 2.5 minutes on
#: 2 cores (torch's default threads: 0.5-0.8 s an iteration here, against 0.75-1.0 s on one thread). It is the end
#: of the path, not a converged planner (docs/gt_perception.md: 1,500 iterations).
PLANNER, DEMO_ITERATIONS = "diffusiondrive_ego", 200
COMPARE_PROTOCOLS = ("sparsedrive", "vad")


def _ddeval(argv: List[str], quiet: bool) -> None:
    """Run one ddeval command in this process; stop the demo with its error if it fails."""
    from ddeval.cli import main

    print(f"\n$ ddeval {' '.join(shlex.quote(a) for a in argv)}", flush=True)
    status = main((["--quiet"] if quiet else []) + argv)
    if status != 0:
        raise SystemExit(status)


def _previews(data: str, out: str) -> None:
    from nuscenes.nuscenes import NuScenes

    from ddeval.viz.preview import preview_keyframe

    nusc = NuScenes(version="v1.0-mini", dataroot=data, verbose=False)
    scene = nusc.scene[0]
    cams, bev = preview_keyframe(nusc, scene, min(10, scene["nbr_samples"] - 1), out)
    print(f"preview           {cams}\n                  {bev}")


def run_demo(data: str, preset: str, out: str, seed: int, workers: int, progress: bool = True,
             configs: str = "configs/baselines", anchors: bool = True, planner_iterations: int = DEMO_ITERATIONS,
             planner_configs: str = "configs/gt_track") -> int:
    """Run the pipeline; outputs go under `out` (infos/, anchors/, baselines/, PLANNER/, tables.md, pictures/).

    anchors=False skips the k-means step (the tiny preset has too few turning samples for 6 anchors per command);
    the planner then starts from generated arcs.
    """
    quiet = not progress
    if not os.path.isdir(os.path.join(data, "v1.0-mini")):
        _ddeval(["make-synthetic", "--out", data, "--preset", preset, "--seed", str(seed),
                 "--workers", str(workers)], quiet)
    os.makedirs(out, exist_ok=True)
    summary = dataset_summary(data, "v1.0-mini")
    print("\n" + format_summary(summary))
    atomic_write_json(os.path.join(out, "summary.json"), summary, indent=2)
    _previews(data, out)
    infos = os.path.join(out, "infos")
    index = os.path.join(infos, "gt_cache", "index.json")
    if not _cache_is_current(index):
        _ddeval(["create-data", "--dataroot", data, "--version", "v1.0-mini", "--out", infos,
                 "--workers", str(workers)] + (["--overwrite"] if os.path.exists(index) else []), quiet)
    anchor_dir = os.path.join(out, "anchors")
    for kind in ("plan", "motion") if anchors else ():
        if not os.path.isfile(os.path.join(anchor_dir, f"kmeans_{kind}_6.npz")):
            _ddeval(["kmeans", "--infos", os.path.join(infos, "train.pkl"), "--kind", kind, "--out", anchor_dir],
                    quiet)
    metrics = [_baseline(name, configs, infos, out, quiet) for name in BASELINES]
    metrics.append(_planner(planner_configs, infos, anchor_dir if anchors else None, out, planner_iterations,
                            quiet))
    tables = []
    for protocol in COMPARE_PROTOCOLS:
        from ddeval.eval.compare import compare, load_metrics_runs

        tables.append(f"### protocol `{protocol}`\n\n" + compare(load_metrics_runs(metrics, protocol)))
    text = "\n".join(tables)
    atomic_write_text(os.path.join(out, "tables.md"), text)
    print("\n" + text)
    print(f"wrote {os.path.join(out, 'tables.md')}")
    _pictures(os.path.join(out, PLANNER, "predictions.json"), infos, os.path.join(out, "pictures"), quiet)
    return 0


def _first_scene(infos: str) -> str:
    """Name of the first val scene of the GT cache (timestamp order)."""
    from ddeval.data.gt_cache import load_gt_cache

    return str(load_gt_cache(infos, "val").arrays["scene_name"][0])


def _pictures(pred: str, infos: str, out: str, quiet: bool) -> None:
    """BEV pictures of the 3 best and 3 worst (by collision) samples and a BEV video of the first val scene; each
    selection is redrawn only when its selection.json is missing or older than the predictions."""
    base = ["visualize", "--pred", pred, "--gt", infos, "--overwrite"]
    jobs = {"best": ["--best", "3"], "worst": ["--worst", "3", "--by", "collision"],
            "video": ["--scene", _first_scene(infos), "--video", "--no-pictures", "--fps", "4"]}
    for name, selection in jobs.items():
        folder = os.path.join(out, name)
        index = os.path.join(folder, "selection.json")
        if os.path.isfile(index) and os.path.getmtime(index) >= os.path.getmtime(pred):
            continue
        _ddeval(base + selection + ["--out", folder], quiet)


def _cache_is_current(index: str) -> bool:
    """Whether the GT cache index at ``index`` exists and has this ddeval's format version."""
    from ddeval.data.gt_cache import FORMAT_VERSION

    try:
        with open(index) as f:
            return json.load(f).get("format_version") == FORMAT_VERSION
    except (OSError, ValueError):
        return False


def _has_data_block(metrics: str) -> bool:
    """Whether a metrics.json records its data (written by a ddeval that knows it; compare ranks by it)."""
    try:
        with open(metrics) as f:
            return isinstance(json.load(f).get("data"), dict)
    except (OSError, ValueError):
        return False


def _baseline(name: str, configs: str, infos: str, out: str, quiet: bool) -> str:
    """Predictions and metrics of one baseline (training it first when it has something to learn)."""
    return _evaluated(os.path.join(configs, f"{name}.py"), os.path.join(out, "baselines", name), infos, quiet,
                      trained=name == "ego_mlp", train_options=["--threads", "1"])


def _planner(configs: str, infos: str, anchor_dir: Optional[str], out: str, iterations: int, quiet: bool) -> str:
    """Predictions and metrics of PLANNER on the ground-truth-perception track, trained `iterations` on the demo's
    infos and k-means anchors (None: generated arcs); the perception heads' own anchors are not read on the track,
    so they are grid-initialised rather than clustered."""
    def anchor(kind: str) -> str:
        return "None" if anchor_dir is None else os.path.join(anchor_dir, f"kmeans_{kind}_6.npz")

    sets = [f"model.motion_anchors={anchor('motion')}", f"model.plan_anchors={anchor('plan')}",
            "model.det_anchors=None", "model.map_anchors=None", f"train.iterations={iterations}",
            f"train.checkpoint_interval={iterations}", f"name={PLANNER}"]
    return _evaluated(os.path.join(configs, f"{PLANNER}.py"), os.path.join(out, PLANNER), infos, quiet,
                      trained=True, sets=sets)


def _evaluated(config: str, folder: str, infos: str, quiet: bool, trained: bool = False,
               sets: Sequence[str] = (), train_options: Sequence[str] = ()) -> str:
    """metrics.json of `config` under `folder` (train/ when `trained`, predictions.json, score/), running what is
    missing; metrics older than the GT cache or without a ``data`` block are recomputed from the predictions.
    `sets`: --set values of every command; `train_options`: more `ddeval train` options."""
    pred = os.path.join(folder, "predictions.json")
    metrics = os.path.join(folder, "score", "metrics.json")
    score = ["score", "--pred", pred, "--gt", infos, "--protocol", "all", "--out", os.path.dirname(metrics),
             "--overwrite"]
    if os.path.isfile(metrics):
        if os.path.getmtime(metrics) < os.path.getmtime(os.path.join(infos, "gt_cache", "index.json")) or \
                not _has_data_block(metrics):
            _ddeval(score, quiet)
        return metrics
    options = [a for s in sets for a in ("--set", s)]
    test = ["test", config, "--data", infos, "--out", pred, "--overwrite"] + options
    if trained:
        work = os.path.join(folder, "train")
        _ddeval(["train", config, "--work-dir", work, "--overwrite", *train_options,
                 "--set", f"data.infos_dir={infos}"] + options, quiet)
        test += ["--checkpoint", work]
    _ddeval(test, quiet)
    _ddeval(score, quiet)
    return metrics


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `ddeval demo`."""
    p.add_argument("--data", default="data/synthetic-mini", help="dataset folder; generated there if absent")
    p.add_argument("--preset", choices=["mini", "tiny"], default="mini", help="preset used when generating")
    p.add_argument("--out", default="work/demo", help="folder for the demo's outputs (infos, anchors, tables)")
    p.add_argument("--seed", type=integer, default=0, help="world seed when generating")
    p.add_argument("--workers", type=positive_int, default=2, help="processes when generating / converting")
    p.add_argument("--configs", default="configs/baselines", help="folder with the baseline config files")


def run(args: argparse.Namespace) -> int:
    check_output_folder(args.out, "--out")
    if os.path.exists(args.data) and not os.path.isdir(os.path.join(args.data, "v1.0-mini")):
        found = "a folder without v1.0-mini/" if os.path.isdir(args.data) else "a file"
        raise InputError(f"--data {args.data}", "a nuScenes dataroot with v1.0-mini/, or a path where the demo "
                         "generates the synthetic one", found, "pass another --data, or an absent path")
    return run_demo(args.data, args.preset, args.out, args.seed, args.workers, progress=not args.quiet,
                    configs=args.configs)
