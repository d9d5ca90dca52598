"""Benchmark: `sparsedrive` protocol scoring, ddeval's vectorised path vs a straightforward per-box shapely loop.

Both compute the same thing (ego box at each waypoint, +0.5 m along the trajectory yaw, shapely `intersects`
against every future box of that step) on the same seeded data of nuScenes val size. Prints both times and the
ratio measured in this one run.

    python tools/benchmarks/planning_speed.py                    # 6019 samples x 6 steps x 40 boxes
    python tools/benchmarks/planning_speed.py --loop-samples 600 # time the loop on a subset and scale it linearly
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np
import shapely
import torch

from ddeval.metrics.planning import box_corners_bev, evaluate_planning, sparsedrive_yaw


def make_data(n: int, t: int, m: int, seed: int):
    """Seeded trajectories (N, T, 2) and N lists of T (M, 7) float32 boxes around them (lidar frame)."""
    rng = np.random.default_rng(seed)
    steps = np.stack([rng.normal(0, 0.3, (n, t)), rng.uniform(0.0, 5.0, (n, t))], -1)
    gt = np.cumsum(steps, axis=1).astype(np.float32)
    pred = (gt + rng.normal(0, 0.7, gt.shape)).astype(np.float32)
    boxes = [[np.concatenate([rng.uniform(-20, 20, (m, 1)), rng.uniform(-10, 40, (m, 1)), np.zeros((m, 1)),
                              rng.uniform(0.5, 5, (m, 1)), rng.uniform(0.5, 2.5, (m, 1)), np.full((m, 1), 1.5),
                              rng.uniform(-3, 3, (m, 1))], axis=1).astype(np.float32) for _ in range(t)]
             for _ in range(n)]
    return pred, gt, np.ones((n, t), np.float32), boxes


def loop_collisions(traj: np.ndarray, boxes) -> np.ndarray:
    """(N, T) collision flags, one shapely test per (sample, step, box)."""
    n, t, _ = traj.shape
    out = np.zeros((n, t), dtype=bool)
    for i in range(n):
        yaw = sparsedrive_yaw(torch.tensor(traj[i:i + 1]))[0].numpy()
        for s in range(t):
            cx = traj[i, s, 0] + 0.5 * math.cos(yaw[s])
            cy = traj[i, s, 1] + 0.5 * math.sin(yaw[s])
            ego = shapely.Polygon(box_corners_bev(np.array([[cx, cy, 0.0, 4.084, 1.85, 1.56, yaw[s]]]))[0])
            for b in boxes[i][s]:
                if ego.intersects(shapely.Polygon(box_corners_bev(b[None].astype(np.float64))[0])):
                    out[i, s] = True
                    break
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--samples", type=int, default=6019)
    p.add_argument("--boxes", type=int, default=40)
    p.add_argument("--loop-samples", type=int, default=None, help="time the loop on this many samples only")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    pred, gt, mask, boxes = make_data(args.samples, 6, args.boxes, args.seed)
    start = time.perf_counter()
    result = evaluate_planning(pred, gt, mask, boxes, protocol="sparsedrive")
    ours = time.perf_counter() - start
    k = args.loop_samples or args.samples
    start = time.perf_counter()
    flags = loop_collisions(pred[:k], boxes[:k]) & ~loop_collisions(gt[:k], boxes[:k])
    loop = (time.perf_counter() - start) * args.samples / k
    agree = np.allclose(flags.mean(0), result.per_sample.filter(like="box_col").to_numpy()[:k].mean(0)) \
        if result.per_sample.filter(like="box_col").shape[1] == 6 else "n/a"
    print(f"samples {args.samples}, boxes per step {args.boxes}, torch threads {torch.get_num_threads()}")
    print(f"ddeval sparsedrive: {ours:.2f} s")
    print(f"per-box loop:       {loop:.2f} s" + (f" (timed on {k} samples, scaled)" if k != args.samples else ""))
    print(f"ratio:              {loop / ours:.1f}x   (per-sample flags agree on the timed part: {agree})")


if __name__ == "__main__":
    main()
