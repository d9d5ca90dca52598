"""`ddeval figures`: paper-style figures of runs, each drawn from files ddeval writes.

* ``modes.png`` (``--pred P --gt G [--scene S]``): keyframes spread over a scene, the top-1 plan above and every
  candidate (coloured by score) below; BEV in each keyframe's LIDAR_TOP frame (x right, y forward, m).
* ``diversity.png`` (``--metrics M.json ...``): the mode diversity D (DiffusionDrive Eq. 1, %) of each run's
  ``multimode`` block, with its min-over-K L2 avg (m) under ``--protocol``.
* ``robustness.png`` (``--robustness SPEC.csv``): L2 avg (m) and collision avg (%) under ``--protocol`` against
  the perception noise of each run. SPEC is a CSV with the header ``method,noise,metrics``: one row per run, the
  method's name (one line per method), the noise level (a number on the x axis, named by ``--noise-label``) and
  the path of the run's metrics.json (relative to the CSV's folder). ``--noise-key KEY`` instead reads the noise
  from each metrics.json's ``meta`` (a dotted path, e.g. ``perception_noise.box_xy_std``) when SPEC is omitted and
  ``--robustness-metrics`` lists the files.

Each figure reads numbers that `ddeval score` computed; none is recomputed here.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ddeval.argtypes import check_output_folder, positive_int
from ddeval.errors import InputError, OutputExistsError
from ddeval.eval.compare import load_metrics_runs
from ddeval.viz import selection
from ddeval.viz.bev import X_RANGE, Y_RANGE, draw_agents, draw_ego, draw_map, draw_plans, matplotlib_pyplot
from ddeval.viz.cameras import save_figure
from ddeval.viz.sample_view import SampleView, sample_view

ROBUSTNESS_HEADER = ("method", "noise", "metrics")


# ------------------------------------------------------------------------------------------------- modes
def spread(items: Sequence[str], n: int) -> List[str]:
    """``n`` items evenly spread over ``items`` (all of them when there are fewer)."""
    if len(items) <= n:
        return list(items)
    return [items[i] for i in np.linspace(0, len(items) - 1, n).round().astype(int)]


def _panel(ax, view: SampleView, title: str) -> None:
    """A compact BEV panel (map, agents, ego, plans) with a one-line title."""
    draw_map(ax, view)
    draw_agents(ax, view)
    draw_ego(ax)
    draw_plans(ax, view)
    ax.set_xlim(X_RANGE[0] * 0.6, X_RANGE[1] * 0.6)
    ax.set_ylim(Y_RANGE[0] * 0.5, Y_RANGE[1])
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=7)


def modes_figure(views: List[SampleView]):
    """2 rows x len(views): top-1 plan (candidates hidden) above, every candidate below."""
    plt = matplotlib_pyplot()
    fig, axes = plt.subplots(2, len(views), figsize=(2.4 * len(views), 5.6), squeeze=False)
    for c, view in enumerate(views):
        top1 = dataclasses.replace(view, pred=dataclasses.replace(view.pred, candidates=None, scores=None),
                                   anchors=None)
        l2 = f"L2 {view.score.l2_avg:.2f} m" if view.score.l2 is not None else "not scored"
        _panel(axes[0][c], top1, f"{view.gt.token[:8]}: top-1, {l2}")
        k = 0 if view.pred.candidates is None else len(view.pred.candidates)
        _panel(axes[1][c], view, f"all {k} candidates")
    fig.suptitle(f"{views[0].gt.scene_name}: top-1 plan (red) vs all candidates (by score, dark = low); "
                 "GT future green", fontsize=8)
    fig.tight_layout()
    return fig


def scene_views(args: argparse.Namespace) -> List[SampleView]:
    """The keyframes of ``--scene`` (default: the first predicted scene with candidates), spread to ``--panels``."""
    from ddeval.viz.command import load_inputs

    card = selection.check_protocol(args.protocol)
    cache, preds = load_inputs(args)
    with_cands = [t for t in cache.tokens if t in preds.results and preds.results[t].candidates is not None]
    if not with_cands:
        raise InputError(args.pred, "candidates (M x 6 x 2) in the results (a multi-mode planner's file)", "none",
                         "draw the modes of a file with candidates")
    scene = args.scene or str(cache[with_cands[0]].scene_name)
    tokens = spread(selection.scene_tokens(cache, preds, scene), args.panels)
    scores = selection.sample_scores(selection.planning_scores(preds, cache, card))
    return [sample_view(cache, t, preds.results[t], selection.score_of(scores, t), card.name, card.reported_col_key)
            for t in tokens]


# --------------------------------------------------------------------------------------------- diversity
def diversity_rows(paths: Sequence[str], protocol: str, labels: Optional[Sequence[str]]
                   ) -> List[Tuple[str, float, float]]:
    """(label, D %, min-over-K L2 avg m) per metrics.json with a ``multimode`` block; one-line error for one
    without it."""
    if labels is not None and len(labels) != len(paths):
        raise InputError("--labels", f"{len(paths)} labels (one per --metrics file)", f"{len(labels)}")
    rows = []
    for i, path in enumerate(paths):
        name, result = load_metrics_runs([path], protocol)[0]
        block = result.get("multimode")
        if not block:
            raise InputError(path, "a multimode block (scored predictions with candidates)", "none",
                             "score a multi-mode planner's file, or leave this one out")
        min_l2 = block["min_over_k_l2"]["protocols"].get(protocol, {}).get("table", [np.nan] * 4)[3]
        rows.append((labels[i] if labels else name, 100.0 * block["diversity"]["D"], float(min_l2)))
    return rows


def diversity_figure(rows: List[Tuple[str, float, float]], protocol: str):
    """Bars of D (%) per run, each labelled with its min-over-K L2 avg."""
    plt = matplotlib_pyplot()
    fig, ax = plt.subplots(figsize=(1.2 + 1.1 * len(rows), 3.2))
    x = np.arange(len(rows))
    bars = ax.bar(x, [r[1] for r in rows], color="tab:purple", alpha=0.8)
    for bar, row in zip(bars, rows):
        ax.text(bar.get_x() + bar.get_width() / 2, bar.get_height(), f"minL2 {row[2]:.2f} m", ha="center",
                va="bottom", fontsize=7)
    ax.set_xticks(x)
    ax.set_xticklabels([r[0] for r in rows], fontsize=7, rotation=15, ha="right")
    ax.set_ylabel("mode diversity D (%)", fontsize=8)
    ax.set_title(f"mode diversity (DiffusionDrive Eq. 1); min-over-K L2 avg under {protocol}", fontsize=8)
    ax.set_ylim(0, max(1.0, 1.25 * max(r[1] for r in rows)))
    fig.tight_layout()
    return fig


# -------------------------------------------------------------------------------------------- robustness
def read_robustness_spec(path: str) -> List[Tuple[str, float, str]]:
    """(method, noise, metrics path) rows of a robustness CSV (header ``method,noise,metrics``)."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as exc:
        raise InputError(f"--robustness {path}", "a readable CSV", exc.strerror or type(exc).__name__) from None
    if not rows or tuple(c.strip() for c in rows[0]) != ROBUSTNESS_HEADER:
        raise InputError(f"--robustness {path}", f"the header {','.join(ROBUSTNESS_HEADER)}",
                         repr(",".join(rows[0])) if rows else "an empty file", "see `ddeval figures --help`")
    out = []
    base = os.path.dirname(os.path.abspath(path))
    for n, row in enumerate(rows[1:], 2):
        if len(row) != 3:
            raise InputError(f"{path}:{n}", "3 fields: method,noise,metrics", f"{len(row)} fields")
        try:
            noise = float(row[1])
        except ValueError:
            raise InputError(f"{path}:{n} noise", "a number", repr(row[1])) from None
        out.append((row[0].strip(), noise, os.path.join(base, row[2].strip())))
    if not out:
        raise InputError(f"--robustness {path}", "at least one run row", "the header alone")
    return out


def noise_from_meta(path: str, key: str) -> float:
    """The number at the dotted ``key`` of a metrics.json's ``meta`` (the predictions file's meta)."""
    with open(path) as f:
        value: Any = json.load(f).get("meta", {})
    for part in key.split("."):
        if not isinstance(value, dict) or part not in value:
            raise InputError(f"{path}: meta.{key}", "a number (the run's perception noise)", "no such key",
                             "pass --noise-key naming where the run records its noise, or a --robustness CSV")
        value = value[part]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"{path}: meta.{key}", "a number", repr(value))
    return float(value)


def robustness_points(runs: List[Tuple[str, float, str]], protocol: str
                      ) -> Dict[str, List[Tuple[float, float, float]]]:
    """{method: [(noise, L2 avg m, collision avg %), ...] sorted by noise} under ``protocol``."""
    out: Dict[str, List[Tuple[float, float, float]]] = {}
    for method, noise, path in runs:
        _, result = load_metrics_runs([path], protocol)[0]
        table = result["table"]
        col_key = result["protocol"]["reported_col_key"]
        out.setdefault(method, []).append((noise, float(table["L2"][3]), 100.0 * float(table[col_key][3])))
    return {m: sorted(p) for m, p in out.items()}


def robustness_figure(points: Dict[str, List[Tuple[float, float, float]]], protocol: str, noise_label: str):
    """Two panels against the noise: L2 avg (m) and collision avg (%), one line per method."""
    plt = matplotlib_pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(7.5, 3.0))
    for method, pts in points.items():
        arr = np.asarray(pts)
        axes[0].plot(arr[:, 0], arr[:, 1], "o-", label=method, ms=4)
        axes[1].plot(arr[:, 0], arr[:, 2], "o-", label=method, ms=4)
    for ax, what in zip(axes, ("L2 avg (m)", "collision avg (%)")):
        ax.set_xlabel(noise_label, fontsize=8)
        ax.set_ylabel(what, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"robustness to perception noise ({protocol})", fontsize=9)
    fig.tight_layout()
    return fig


# ------------------------------------------------------------------------------------------------ command
def planned(args: argparse.Namespace) -> Dict[str, str]:
    """{figure: path} of the figures the given inputs ask for; one-line error when none is asked for."""
    want = {"modes": args.pred is not None, "diversity": bool(args.metrics),
            "robustness": args.robustness is not None or bool(args.robustness_metrics)}
    if not any(want.values()):
        raise InputError("ddeval figures", "--pred (modes), --metrics (diversity) or --robustness (robustness)",
                         "none of them", "see `ddeval figures --help`")
    paths = {name: os.path.join(args.out, f"{name}.png") for name, on in want.items() if on}
    for path in paths.values():
        if os.path.exists(path) and not args.overwrite:
            raise OutputExistsError(path)
    return paths


def robustness_runs(args: argparse.Namespace) -> List[Tuple[str, float, str]]:
    """The (method, noise, metrics) runs of ``--robustness`` or of ``--robustness-metrics`` + ``--noise-key``."""
    if args.robustness is not None:
        return read_robustness_spec(args.robustness)
    if not args.noise_key:
        raise InputError("--robustness-metrics", "--noise-key KEY with it (where each run's meta records its noise)",
                         "no --noise-key", "or write a --robustness CSV")
    return [(load_metrics_runs([p], args.protocol)[0][0], noise_from_meta(p, args.noise_key), p)
            for p in args.robustness_metrics]


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``ddeval figures``."""
    p.add_argument("--out", required=True, help="folder for modes.png, diversity.png, robustness.png")
    p.add_argument("--pred", default=None, help="modes: a predictions file with candidates")
    p.add_argument("--gt", default=None, help="modes: the folder `ddeval create-data` wrote")
    p.add_argument("--split", default="val", help="modes: GT cache split")
    p.add_argument("--scene", default=None, help="modes: scene name or token (default: the first predicted one)")
    p.add_argument("--panels", type=positive_int, default=4, help="modes: keyframes shown")
    p.add_argument("--metrics", nargs="+", default=None, help="diversity: metrics.json files (ddeval score)")
    p.add_argument("--labels", nargs="+", default=None, help="diversity: one label per --metrics file")
    p.add_argument("--robustness", default=None, help="robustness: CSV method,noise,metrics (module docstring)")
    p.add_argument("--robustness-metrics", nargs="+", default=None,
                   help="robustness: metrics.json files whose meta records the noise (with --noise-key)")
    p.add_argument("--noise-key", default=None, help="robustness: dotted key of the noise in each file's meta")
    p.add_argument("--noise-label", default="perception noise", help="robustness: x-axis label")
    p.add_argument("--protocol", default="sparsedrive", help="protocol of the L2 / collision numbers")
    p.add_argument("--dpi", type=positive_int, default=90, help="resolution")
    p.add_argument("--overwrite", action="store_true", help="replace figures already in --out")


def run(args: argparse.Namespace) -> int:
    """``ddeval figures``: every figure its inputs ask for."""
    selection.check_protocol(args.protocol)
    check_output_folder(args.out, "--out")
    paths = planned(args)
    if "modes" in paths and args.gt is None:
        raise InputError("--pred", "--gt INFOS_DIR with it", "no --gt", "add the folder `ddeval create-data` wrote")
    figures = {}
    if "modes" in paths:
        figures["modes"] = modes_figure(scene_views(args))
    if "diversity" in paths:
        figures["diversity"] = diversity_figure(diversity_rows(args.metrics, args.protocol, args.labels),
                                                args.protocol)
    if "robustness" in paths:
        figures["robustness"] = robustness_figure(robustness_points(robustness_runs(args), args.protocol),
                                                  args.protocol, args.noise_label)
    os.makedirs(args.out, exist_ok=True)
    for name, fig in figures.items():
        print(save_figure(fig, paths[name], args.dpi))
    return 0
