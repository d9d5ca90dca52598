"""How well anchors cover the data they were clustered from: a coverage table (JSON + text) and a PNG.

Coverage, per group (command / class / all):

* plan, motion: for every GT future, the **minimum over the group's anchors of the mean over waypoints of the
  L2 distance** (a min-ADE, metres; plan in the lidar frame, motion in the agent frame). Reported: the sample
  count, the mean of that min-ADE, the share of futures with min-ADE <= 1 m and <= 2 m, and the share of
  **stationary** futures: final displacement (distance of the last waypoint from the start) < 0.5 m.
* det: 3-D distance of every box centre to its nearest anchor centre; map: 2-D distance of every polyline's mean
  vertex to its nearest anchor centre. Same mean / <= 1 m / <= 2 m shares; no stationary share.

Pictures use matplotlib's Agg backend (no display needed); x is the horizontal axis, y the vertical one.
"""
from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any, Dict, Union

import numpy as np

from ddeval.anchors.build import AnchorSet
from ddeval.fileio import atomic_write, atomic_write_text
from ddeval.anchors.kmeans import assign

#: A future whose last waypoint is less than this far (m) from its start is "stationary".
STATIONARY_M = 0.5
#: Thresholds (m) of the "within" shares.
WITHIN_M = (1.0, 2.0)
#: Most GT samples drawn per panel (a fixed random subset beyond that).
MAX_DRAWN = 3000


def coverage(anchor_set: AnchorSet) -> Dict[str, Any]:
    """Coverage of ``anchor_set`` over its own groups; JSON-serialisable dict (see module docstring)."""
    kind = anchor_set.kind
    groups = {}
    for g, (name, data) in enumerate(zip(anchor_set.groups.names, anchor_set.groups.data)):
        groups[name] = _group_coverage(kind, data, _group_anchors(anchor_set, g))
    metric = {
        "plan": "min over anchors of mean-over-6-waypoints L2 (m), lidar frame",
        "motion": "min over anchors of mean-over-12-waypoints L2 (m), agent frame",
        "det": "3-D distance from box centre to nearest anchor centre (m), lidar frame",
        "map": "2-D distance from polyline mean vertex to nearest anchor centre (m), lidar frame",
    }[kind]
    return {"kind": kind, "k": anchor_set.meta["k"], "metric": metric, "stationary_m": STATIONARY_M,
            "within_m": list(WITHIN_M), "groups": groups}


def format_coverage(report: Dict[str, Any]) -> str:
    """A plain-text table of :func:`coverage`'s output."""
    lines = [f"{report['kind']} anchors (K={report['k']}): {report['metric']}",
             f"{'group':<22}{'n':>9}{'mean m':>9}{'<=1m':>8}{'<=2m':>8}{'stationary':>12}"]
    for name, g in report["groups"].items():
        stat = "" if g.get("stationary") is None else f"{g['stationary']:.3f}"
        lines.append(f"{name:<22}{g['n']:>9}{g['mean_m']:>9.3f}{g['within_1m']:>8.3f}{g['within_2m']:>8.3f}"
                     f"{stat:>12}")
    return "\n".join(lines)


def write_coverage(path: Union[str, Path], report: Dict[str, Any], overwrite: bool = False) -> Path:
    """Write the coverage dict as indented JSON, atomically."""
    return atomic_write_text(path, json.dumps(report, indent=2, sort_keys=True) + "\n", overwrite)


def plot_anchors(path: Union[str, Path], anchor_set: AnchorSet, overwrite: bool = False) -> Path:
    """Draw the anchors over (a subset of) the data and save a PNG atomically."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = _figure(Figure, anchor_set)
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    return atomic_write(path, lambda f: f.write(buf.getvalue()), overwrite)


# ----------------------------------------------------------------------------------------------------------------


def _group_anchors(anchor_set: AnchorSet, g: int) -> np.ndarray:
    """Anchors of group g as (K, T, 2) trajectories (plan/motion) or (K, D) points (det xyz / map centre)."""
    a = anchor_set.anchors
    if anchor_set.kind in ("plan", "motion"):
        return a[g]
    if anchor_set.kind == "det":
        return a[:, :3]
    return a.mean(axis=1)


def _group_coverage(kind: str, data: np.ndarray, anchors: np.ndarray) -> Dict[str, Any]:
    if kind in ("plan", "motion"):
        dist = min_ade(data, anchors)
        stationary = float(np.mean(np.linalg.norm(data[:, -1], axis=-1) < STATIONARY_M)) if len(data) else 0.0
    else:
        _, d2 = assign(data, anchors)
        dist, stationary = np.sqrt(d2), None
    n = int(len(dist))
    return {
        "n": n,
        "mean_m": float(dist.mean()) if n else float("nan"),
        "within_1m": float(np.mean(dist <= WITHIN_M[0])) if n else 0.0,
        "within_2m": float(np.mean(dist <= WITHIN_M[1])) if n else 0.0,
        "stationary": stationary,
    }


def min_ade(trajs: np.ndarray, anchors: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Per trajectory (N, T, 2): min over anchors (K, T, 2) of the mean over waypoints of the L2 distance (N,)."""
    out = np.empty(len(trajs))
    for s in range(0, len(trajs), chunk):
        diff = trajs[s:s + chunk, None] - anchors[None]  # (n, K, T, 2)
        out[s:s + chunk] = np.linalg.norm(diff, axis=-1).mean(axis=-1).min(axis=-1)
    return out


def _subset(data: np.ndarray, seed: int = 0) -> np.ndarray:
    if len(data) <= MAX_DRAWN:
        return data
    idx = np.random.default_rng(seed).choice(len(data), MAX_DRAWN, replace=False)
    return data[np.sort(idx)]


def _figure(figure_cls: Any, s: AnchorSet) -> Any:
    """A matplotlib Figure (no pyplot state) of the anchors of ``s`` over its data."""
    from matplotlib import colormaps

    if s.kind in ("plan", "motion"):
        return _trajectory_figure(figure_cls(figsize=_figsize(s), layout="constrained"), s, colormaps)
    fig = figure_cls(figsize=(6, 8), layout="constrained")
    ax = fig.subplots()
    data = _subset(s.groups.data[0])
    ax.scatter(data[:, 0], data[:, 1], s=1, c="0.75", label=f"data ({len(s.groups.data[0])})")
    if s.kind == "det":
        ax.scatter(s.anchors[:, 0], s.anchors[:, 1], s=4, c=np.arange(len(s.anchors)), cmap="viridis",
                   label=f"{len(s.anchors)} anchor centres")
        ax.set_title("det anchors (BEV, lidar frame)")
    else:
        for i, seg in enumerate(s.anchors):
            ax.plot(seg[:, 0], seg[:, 1], lw=1, color=colormaps["tab20"](i % 20))
        ax.set_title(f"map anchors: {len(s.anchors)} segments over polyline mean points (lidar frame)")
    ax.set_xlabel("x (m, right)")
    ax.set_ylabel("y (m, forward)")
    ax.set_aspect("equal")
    ax.legend(loc="upper right", fontsize=7)
    return fig


def _grid(s: AnchorSet) -> tuple:
    cols = 3 if s.kind == "plan" else 5
    return int(np.ceil(len(s.groups.names) / cols)), cols


def _figsize(s: AnchorSet) -> tuple:
    rows, cols = _grid(s)
    return 4 * cols, 4.5 * rows


def _trajectory_figure(fig: Any, s: AnchorSet, colormaps: Any) -> Any:
    names = s.groups.names
    rows, cols = _grid(s)
    axes = fig.subplots(rows, cols, squeeze=False)
    for g, name in enumerate(names):
        ax = axes[g // cols][g % cols]
        data = _subset(s.groups.data[g], seed=g)
        for t in data:
            ax.plot(*_xy(s.kind, t), color="0.8", lw=0.5, zorder=1)
        for j, a in enumerate(s.anchors[g]):
            ax.plot(*_xy(s.kind, a), color=colormaps["tab10"](j % 10), lw=2, marker="o", ms=3, zorder=2)
        ax.set_title(f"{name} (n={len(s.groups.data[g])})")
        ax.set_aspect("equal", adjustable="datalim")
        if s.kind == "plan":
            ax.set_xlabel("x (m, right)")
            ax.set_ylabel("y (m, forward)")
        else:
            ax.set_xlabel("x (m, along heading)")
            ax.set_ylabel("y (m, left)")
    for g in range(len(names), rows * cols):
        axes[g // cols][g % cols].axis("off")
    frame = "lidar frame" if s.kind == "plan" else "agent frame"
    fig.suptitle(f"{s.kind} anchors (K={s.meta['k']}, {frame}); GT futures in grey")
    return fig


def _xy(kind: str, traj: np.ndarray) -> tuple:
    """Waypoints (T, 2) with the start point prepended, as (x, y) sequences."""
    pts = np.concatenate([np.zeros((1, 2)), traj])
    return pts[:, 0], pts[:, 1]
