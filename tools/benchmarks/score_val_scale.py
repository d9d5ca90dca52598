"""Benchmark: `ddeval score --protocol all` end to end at nuScenes val size (6019 samples), wall time and peak memory.

Builds a val-size GT cache in the real format by tiling the records of an existing cache (new sample and scene
tokens per copy, written with ``ddeval.data.gt_cache.pack_records`` / ``write_npz`` / ``index_json``, as
`ddeval create-data` writes it) and a predictions file (plans = GT + seeded noise, 6 candidates each), then times
`ddeval score --protocol all --out DIR` in a child process: GT cache read and check, prediction validation, all five
protocols, metrics.json and the per-sample CSVs (detection-free). Peak memory is the child's maximum resident set
(``resource.getrusage(RUSAGE_CHILDREN)``). Prints the figures of this one run.

    python tools/benchmarks/score_val_scale.py --source data/infos          # a create-data folder to tile
    python tools/benchmarks/score_val_scale.py --source data/infos --samples 6019 --profile
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ddeval.data import gt_cache as gtc
from ddeval.eval.predictions import make_meta, write_predictions

_FIELDS = ("token", "scene_token", "scene_name", "timestamp", "ego_fut", "ego_fut_mask", "command", "ego_global_xy",
           "fut_boxes", "fut_box_names", "fut_box_heading", "fut_box_num_lidar_pts", "fut_box_num_radar_pts",
           "fut_box_instance", "agent_boxes", "agent_names", "agent_num_lidar_pts", "agent_num_radar_pts",
           "agent_instance", "agent_visibility", "agent_global_xy", "agent_fut", "agent_fut_mask", "agent_fut_yaw",
           "ped_crossings", "boundaries", "dividers", "lidar2ego_translation", "lidar2ego_rotation",
           "bevplanner_boundaries", "bevplanner_map_fallback")


def tiled_records(source: str, n: int) -> list:
    """n GT records: the source cache's samples (all splits, time order) repeated, each copy with its own tokens."""
    base = []
    for split in ("train", "val"):
        try:
            cache = gtc.load_gt_cache(source, split)
        except Exception:  # a split the source lacks
            continue
        base += [{k: getattr(cache[i], k) for k in _FIELDS} for i in range(len(cache))]
    span = max(r["timestamp"] for r in base) - min(r["timestamp"] for r in base) + 10 ** 6
    out = []
    for j in range(n):
        r = dict(base[j % len(base)])
        copy = j // len(base)
        r["token"], r["scene_token"] = f"{r['token']}-{copy}", f"{r['scene_token']}-{copy}"
        r["timestamp"] = int(r["timestamp"]) + copy * span
        out.append(r)
    return sorted(out, key=lambda r: r["timestamp"])


def write_inputs(folder: Path, records: list, seed: int) -> str:
    """The GT cache (DIR/gt_cache) and a predictions file with plans and 6 candidates; returns the file's path."""
    cache_dir = folder / "gt" / "gt_cache"
    cache_dir.mkdir(parents=True)
    sha = gtc.write_npz(cache_dir / "val.npz", gtc.pack_records(records))
    index = gtc.index_json({"val": {"file": "val.npz", "samples": len(records), "sha256": sha}},
                           {"dataset": "tiled benchmark cache"})
    (cache_dir / gtc.INDEX_NAME).write_text(json.dumps(index))
    rng = np.random.default_rng(seed)
    results = {}
    for r in records:
        plan = np.asarray(r["ego_fut"]) + rng.normal(0, 0.5, (6, 2))
        cand = plan[None] + rng.normal(0, 1.0, (6, 6, 2))
        results[r["token"]] = {"plan": plan.tolist(), "candidates": cand.tolist(), "scores": rng.random(6).tolist()}
    path = str(folder / "predictions.json")
    write_predictions(path, make_meta("benchmark", camera=False, command=False, command_source="none"), results)
    return path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--source", required=True, help="a `ddeval create-data` folder whose records are tiled")
    p.add_argument("--samples", type=int, default=6019)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--profile", action="store_true", help="also run the score under cProfile and print the top 15")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        start = time.perf_counter()
        pred = write_inputs(folder, tiled_records(args.source, args.samples), args.seed)
        built = time.perf_counter() - start
        ddeval = [sys.executable, "-m", "ddeval.cli"]
        cmd = ddeval + ["score", "--pred", pred, "--gt", str(folder / "gt"), "--protocol", "all", "--out",
                        str(folder / "out")]
        start = time.perf_counter()
        run = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - start
        peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # KiB -> MiB (Linux)
        if run.returncode:
            raise SystemExit(run.stderr)
        files = sorted(os.listdir(folder / "out"))
        print(f"samples {args.samples} (tiled from {args.source}); inputs built in {built:.1f} s; "
              f"cache {os.path.getsize(folder / 'gt' / 'gt_cache' / 'val.npz') / 2 ** 20:.1f} MiB, "
              f"predictions {os.path.getsize(pred) / 2 ** 20:.1f} MiB")
        print(f"ddeval score --protocol all: wall {wall:.2f} s, peak memory {peak:.0f} MiB; wrote {files}")
        if args.profile:
            prof = str(folder / "score.prof")
            subprocess.run([sys.executable, "-m", "cProfile", "-o", prof, "-m", "ddeval.cli"] + cmd[3:-2]
                           + ["--out", str(folder / "out2")], check=True, capture_output=True)
            import pstats

            pstats.Stats(prof).sort_stats("cumulative").print_stats(25)


if __name__ == "__main__":
    main()
