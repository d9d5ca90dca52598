"""Benchmark: `evaluate_planning` time and peak memory per protocol at 404 / 1500 / 6019 / 24000 samples.

Data: `planning_speed.py`'s seeded set (6 steps x 40 future boxes per step, float32, lidar frame). Each
(protocol, size) runs in its own child process, so its peak memory (maximum resident set, inputs and imports
included) is its own; the time is that of the one `evaluate_planning(..., protocol=P)` call. The growth exponent
is the least-squares slope of log(time) on log(samples) between 1500 and 24000. Prints the figures of this run.

    python tools/benchmarks/scoring_scale.py
    python tools/benchmarks/scoring_scale.py --sizes 404 6019 --protocols stp3 bevplanner
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys

_CHILD = r"""
import json, resource, sys, time
sys.path.insert(0, {here!r})
from planning_speed import make_data
from ddeval.metrics.planning import evaluate_planning
n, protocol = int(sys.argv[1]), sys.argv[2]
pred, gt, mask, boxes = make_data(n, 6, 40, 0)
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
start = time.perf_counter()
evaluate_planning(pred, gt, mask, boxes, protocol=protocol)
wall = time.perf_counter() - start
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({{"time_s": wall, "peak_mib": peak / 1024, "inputs_mib": before / 1024}}))
"""


def measure(n: int, protocol: str) -> dict:
    """One child process: time and peak memory of one evaluate_planning call."""
    import os

    code = _CHILD.format(here=os.path.dirname(os.path.abspath(__file__)))
    out = subprocess.run([sys.executable, "-c", code, str(n), protocol], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def exponent(sizes, times) -> float:
    """Least-squares slope of log(time) against log(size)."""
    xs, ys = [math.log(s) for s in sizes], [math.log(t) for t in times]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[404, 1500, 6019, 24000])
    p.add_argument("--protocols", nargs="+", default=["sparsedrive", "stp3", "vad", "uniad", "bevplanner"])
    args = p.parse_args()
    print("| protocol | " + " | ".join(f"{n} samples: s / peak MiB (inputs MiB)" for n in args.sizes)
          + " | exponent 1500-24000 |")
    print("|---" * (len(args.sizes) + 2) + "|")
    for protocol in args.protocols:
        rows = [measure(n, protocol) for n in args.sizes]
        fit = [(n, r["time_s"]) for n, r in zip(args.sizes, rows) if 1500 <= n <= 24000]
        slope = f"{exponent(*zip(*fit)):.2f}" if len(fit) >= 2 else "n/a"
        cells = [f"{r['time_s']:.2f} / {r['peak_mib']:.0f} ({r['inputs_mib']:.0f})" for r in rows]
        print(f"| {protocol} | " + " | ".join(cells) + f" | {slope} |", flush=True)


if __name__ == "__main__":
    main()
