"""Benchmark: `ddeval score` with the scene bootstrap on vs off, on one predictions file, measured in one process.

Scores the file `--repeats` times with `--bootstrap 0` and with `--bootstrap N` (default 1000), alternating so that
a change of load on a shared machine hits both alike (scoring in-process, `ddeval.eval.score.score`, no output
folder: reading the GT cache and the predictions, every protocol, the tables; the intervals in the second). Prints
the median wall time of each and their ratio (the issue-19 bound: within 2x).

    python tools/benchmarks/score_bootstrap_time.py --pred work/cv_trainval.json --gt data/infos-trainval
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from typing import Dict, List, Optional, Sequence

from ddeval.eval.score import score


def main(argv: Optional[Sequence[str]] = None) -> Dict[str, object]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pred", required=True)
    p.add_argument("--gt", required=True)
    p.add_argument("--split", default="val")
    p.add_argument("--protocol", default="all")
    p.add_argument("--bootstrap", type=int, default=1000)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    times: Dict[int, List[float]] = {0: [], args.bootstrap: []}
    for _ in range(args.repeats):
        for n in times:
            t0 = time.perf_counter()
            doc = score(args.pred, args.gt, [args.protocol], split=args.split, bootstrap=n)
            times[n].append(time.perf_counter() - t0)
    off, on = statistics.median(times[0]), statistics.median(times[args.bootstrap])
    out = {"samples": doc["gt"]["scored"], "protocol": args.protocol, "resamples": args.bootstrap,
           "seconds_off": [round(t, 3) for t in times[0]], "seconds_on": [round(t, 3) for t in times[args.bootstrap]],
           "median_off_s": round(off, 3), "median_on_s": round(on, 3), "ratio": round(on / off, 3)}
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
