"""Check: the scene-bootstrap 95 % interval narrows as 1 / sqrt(scenes), on subsets of one scored val split.

Reads the per-sample CSV that `ddeval score --out DIR` wrote for a protocol (``DIR/per_sample_<protocol>.csv``),
draws ``--subsets`` random sets of S of its scenes for each S of ``--sizes`` (seeded, without replacement), and runs
the bootstrap of ``ddeval score`` (:func:`ddeval.eval.bootstrap.protocol_intervals`) on each. Prints per S the mean
interval width of L2 and of the reported collision (all samples, 1 / 2 / 3 s and avg) and ``width * sqrt(S)``
relative to the full split's: 1.0 where the 1 / sqrt(S) law holds. Subsets of one split share one population of
scenes, so the law can be checked there; two different val sets (the synthetic mini val and the trainval-scale one)
also differ in their scenes.

    python tools/benchmarks/bootstrap_width_scaling.py --score work/tv/score_cv --protocol sparsedrive
"""
from __future__ import annotations

import argparse
import json
import math
import os
from typing import Dict, List, Optional, Sequence

import numpy as np
import pandas as pd

from ddeval.eval.bootstrap import COLUMNS, protocol_intervals
from ddeval.metrics.protocols import get_protocol


def widths(frame: pd.DataFrame, protocol: str, resamples: int, seed: int) -> Dict[str, List[float]]:
    """{figure: [hi - lo per column]} of the "all" group of one frame's bootstrap."""
    card = get_protocol(protocol)
    out = protocol_intervals(card, frame, resamples, seed)["groups"]["all"]
    return {k: [hi - lo for lo, hi in zip(out[k]["lo"], out[k]["hi"])] for k in ("L2", card.reported_col_key)}


def main(argv: Optional[Sequence[str]] = None) -> Dict[str, object]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--score", required=True, help="a `ddeval score --out` folder")
    p.add_argument("--protocol", default="sparsedrive")
    p.add_argument("--sizes", type=int, nargs="+", default=[2, 5, 10, 20, 40, 75])
    p.add_argument("--subsets", type=int, default=40, help="random scene subsets per size")
    p.add_argument("--resamples", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    frame = pd.read_csv(os.path.join(args.score, f"per_sample_{args.protocol}.csv"), keep_default_na=False,
                        na_values=[""])
    frame["evaluated"] = frame["evaluated"].astype(str).str.lower().isin(("true", "1"))
    frame = frame[frame["evaluated"]].reset_index(drop=True)
    scenes = frame["scene_token"].unique()
    total = len(scenes)
    full = widths(frame, args.protocol, args.resamples, args.seed)
    rng = np.random.default_rng(args.seed)
    rows = []
    for size in [s for s in args.sizes if s < total] + [total]:
        draws = [full] if size == total else []
        for _ in range(0 if size == total else args.subsets):
            keep = set(rng.choice(scenes, size, replace=False))
            draws.append(widths(frame[frame["scene_token"].isin(keep)], args.protocol, args.resamples, args.seed))
        row = {"scenes": size, "subsets": len(draws)}
        for key in full:
            mean = np.nanmean([d[key] for d in draws], 0)
            row[key] = {"mean_width": [round(float(v), 5) for v in mean],
                        "width_x_sqrt_rel": [round(float(v * math.sqrt(size) / (f * math.sqrt(total))), 3)
                                             if f > 0 else None for v, f in zip(mean, full[key])]}
        rows.append(row)
    print(f"{args.protocol}: {total} scenes, {len(frame)} evaluated samples; width*sqrt(S) / the full split's "
          f"(1.0 = the 1/sqrt(S) law), columns {list(COLUMNS)}")
    for r in rows:
        cells = "; ".join(f"{k} w {r[k]['mean_width']} rel {r[k]['width_x_sqrt_rel']}" for k in full)
        print(f"S={r['scenes']:4d} ({r['subsets']} subsets): {cells}")
    out = {"protocol": args.protocol, "scenes": total, "samples": len(frame), "rows": rows}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
