"""The planning-robustness curve of the GT-perception track: L2 and collision of each planner as its perception
degrades, from the `ddeval score` metrics.json files of one trained planner tested under several noise settings.

Each file's perception noise is read from its predictions meta (``meta.inputs.perception_noise``), so nothing has
to be named by hand; rows are the planners (``NAME=METRICS.json`` groups, repeatable), columns the noise settings.
Writes a Markdown table (stdout, or ``--out-md``) and, with ``--out-png``, a plot (L2 avg and collision avg against
position noise and against the miss rate; a point per file that varies one of them, the others zero).

    python tools/gt_perception_robustness.py dd=work/rb/dd_*/metrics.json sd=work/rb/sd_*/metrics.json \\
        --protocol sparsedrive --out-md work/rb/robustness.md --out-png docs/images/gt_robustness.png
"""
from __future__ import annotations

import argparse
import glob
import json
import sys
from typing import Any, Dict, List, Tuple

#: The two noise axes the curve plots (every other setting zero).
AXES = (("position_m", "position noise (m, std per axis)"), ("miss_rate", "miss rate"))


def read_point(path: str, protocol: str) -> Tuple[Dict[str, float], float, float]:
    """(noise settings, L2 avg m, collision avg %) of one metrics.json under ``protocol``."""
    with open(path) as f:
        doc = json.load(f)
    inputs = (doc.get("meta") or {}).get("inputs") or {}
    if inputs.get("perception") != "ground_truth":
        sys.exit(f"{path}: expected a run on the GT-perception track (meta.inputs.perception 'ground_truth'), found "
                 f"{inputs.get('perception')!r}; test it with --set data.loader=gt_perception")
    if protocol not in doc.get("planning", {}):
        sys.exit(f"{path}: expected protocol {protocol!r} in its planning block, found {sorted(doc['planning'])}; "
                 f"score it with --protocol {protocol} (or all)")
    result = doc["planning"][protocol]
    col_key = result["protocol"].get("reported_col_key", "obj_box_col")
    table = result["table"]
    return dict(inputs.get("perception_noise") or {}), float(table["L2"][3]), 100.0 * float(table[col_key][3])


def label(noise: Dict[str, float]) -> str:
    """A column name: the non-zero settings (``clean`` when none)."""
    parts = [f"{k} {v:g}" for k, v in noise.items() if k != "seed" and v]
    return ", ".join(parts) or "clean"


def collect(groups: List[str], protocol: str) -> Dict[str, List[Tuple[Dict[str, float], float, float]]]:
    """{planner: [(noise, L2, Col), ...]} of ``NAME=GLOB`` arguments."""
    out: Dict[str, List[Tuple[Dict[str, float], float, float]]] = {}
    for group in groups:
        if "=" not in group:
            sys.exit(f"{group!r}: expected NAME=METRICS_GLOB, e.g. dd=work/rb/dd_*/metrics.json")
        name, pattern = group.split("=", 1)
        paths = sorted(glob.glob(pattern))
        if not paths:
            sys.exit(f"{pattern!r}: expected metrics.json files of `ddeval score`, found none")
        out.setdefault(name, []).extend(read_point(p, protocol) for p in paths)
    return out


def markdown(points: Dict[str, List[Tuple[Dict[str, float], float, float]]], protocol: str) -> str:
    """One table: rows = planners, columns = noise settings (clean first), cells ``L2 m / Col %``."""
    columns: List[str] = []
    for rows in points.values():
        for noise, _, _ in sorted(rows, key=lambda r: (r[0].get("miss_rate", 0), r[0].get("position_m", 0))):
            if label(noise) not in columns:
                columns.append(label(noise))
    columns.sort(key=lambda c: (c != "clean", c))
    lines = [f"L2 avg (m) / Col avg (%) [{protocol}], GT-perception track, noise at test time only",
             "", "| planner | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
    for name, rows in points.items():
        cell = {label(n): f"{l2:.2f} / {col:.2f}" for n, l2, col in rows}
        lines.append(f"| {name} | " + " | ".join(cell.get(c, "–") for c in columns) + " |")
    return "\n".join(lines) + "\n"


def on_axis(rows: List[Tuple[Dict[str, float], float, float]], axis: str) -> List[Tuple[float, float, float]]:
    """(value, L2, Col) of the rows that vary only ``axis`` (or nothing), sorted by the value."""
    keep = [(n.get(axis, 0.0), l2, col) for n, l2, col in rows
            if all(not v for k, v in n.items() if k not in ("seed", axis))]
    return sorted(keep)


def plot(points: Dict[str, List[Tuple[Dict[str, float], float, float]]], protocol: str, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(9, 6.5), constrained_layout=True)
    for j, (axis, title) in enumerate(AXES):
        for name, rows in points.items():
            xs = on_axis(rows, axis)
            axes[0, j].plot([x for x, _, _ in xs], [v for _, v, _ in xs], "o-", label=name)
            axes[1, j].plot([x for x, _, _ in xs], [c for _, _, c in xs], "o-", label=name)
        axes[0, j].set(xlabel=title, ylabel=f"L2 avg (m) [{protocol}]")
        axes[1, j].set(xlabel=title, ylabel=f"Col avg (%) [{protocol}]")
    axes[0, 0].legend()
    fig.suptitle("GT-perception track: planners trained on clean GT, tested under perception noise")
    fig.savefig(path, dpi=110)


def main(argv: Any = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("groups", nargs="+", help="NAME=METRICS_GLOB, one per planner")
    p.add_argument("--protocol", default="sparsedrive")
    p.add_argument("--out-md", help="write the table here (else stdout)")
    p.add_argument("--out-png", help="write the plot here")
    args = p.parse_args(argv)
    points = collect(args.groups, args.protocol)
    text = markdown(points, args.protocol)
    if args.out_md:
        with open(args.out_md, "w") as f:
            f.write(text)
    else:
        print(text, end="")
    if args.out_png:
        plot(points, args.protocol, args.out_png)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
