"""Bird's-eye view of one predicted sample: map, GT and predicted boxes, the GT ego future, the plan, its candidates
coloured by score, the anchors, and the steps that collide under the chosen protocol.

Frame: the sample's current LIDAR_TOP frame, x right, y forward, metres (the frame of the predictions file and of
the GT cache). The axes span ``X_RANGE`` x ``Y_RANGE``. Drawing reads arrays only; it never changes them.
"""
from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

from ddeval.geometry import box_corners_2d
from ddeval.viz.sample_view import SampleView

X_RANGE = (-25.0, 25.0)
Y_RANGE = (-15.0, 45.0)
EGO_SIZE = (4.084, 1.85)  # length, width (m): the protocols' ego box
MAP_STYLES = {"ped_crossings": dict(color="tab:green", lw=1.0), "dividers": dict(color="tab:purple", lw=0.8,
                                                                                  ls="--"),
              "boundaries": dict(color="0.3", lw=1.2)}
COMMAND_NAMES = ("right", "left", "straight")


def matplotlib_pyplot():
    """pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _lines(ax, lines, **style) -> None:
    """Polylines (a sequence of (n_i, 2) arrays, or one (L, n, 2) array) as one LineCollection on ``ax``, drawn among
    the plotted lines (zorder 2) in the order given: one artist, where a plot call per line made a Line2D each (a
    video frame had ~300)."""
    from matplotlib.collections import LineCollection

    if len(lines):
        ax.add_collection(LineCollection(lines, zorder=2, **style), autolim=False)


def _from_origin(paths: np.ndarray) -> np.ndarray:
    """(K, T, 2) waypoints -> (K, T + 1, 2) polylines that start at the ego's origin."""
    return np.concatenate([np.zeros((len(paths), 1, 2)), paths], axis=1)


def draw_boxes(ax, boxes: np.ndarray, colour: str, fill: bool, alpha: float, lw: float = 0.8) -> None:
    """(M, 7) boxes [x, y, z, l, w, h, yaw] as footprints (lidar frame); a short line marks each heading."""
    if boxes is None or not len(boxes):
        return
    from matplotlib.collections import PolyCollection

    corners = box_corners_2d(boxes[:, :2], boxes[:, 3], boxes[:, 4], boxes[:, 6])  # (M, 4, 2)
    if fill:
        ax.add_collection(PolyCollection(corners, facecolors=colour, alpha=alpha, linewidths=0), autolim=False)
    _lines(ax, np.concatenate([corners, corners[:, :1]], axis=1), colors=colour, linewidths=lw,
           alpha=min(1.0, alpha + 0.3))  # (M, 5, 2): closed outlines
    fronts = 0.5 * (corners[:, 0] + corners[:, 3])
    _lines(ax, np.stack([boxes[:, :2], fronts], axis=1), colors=colour, linewidths=lw)  # (M, 2, 2): headings


def draw_map(ax, view: SampleView) -> None:
    """The GT map polylines of the sample (ped crossings, dividers, boundaries)."""
    for name, style in MAP_STYLES.items():
        _lines(ax, getattr(view.gt, name), colors=style["color"], linewidths=style["lw"],
               linestyles=style.get("ls", "-"))


def draw_agents(ax, view: SampleView) -> None:
    """Current GT boxes with their valid GT futures, then predicted boxes and their most probable forecasts."""
    gt = view.gt
    draw_boxes(ax, gt.agent_boxes, "tab:blue", fill=True, alpha=0.35)
    _lines(ax, [fut[mask] for fut, mask in zip(gt.agent_fut, gt.agent_fut_mask) if mask.any()], colors="tab:blue",
           linewidths=0.6, alpha=0.4)
    if view.det_boxes is not None:
        keep = view.det_scores >= 0.3 if view.det_scores is not None else slice(None)
        draw_boxes(ax, view.det_boxes[keep], "tab:orange", fill=False, alpha=0.7, lw=1.0)
        if view.forecasts is not None and len(view.forecasts) == len(view.det_boxes):
            _lines(ax, list(view.forecasts[keep]), colors="tab:orange", linewidths=0.7, alpha=0.6)


def draw_ego(ax) -> None:
    """The ego box at the lidar origin, heading +y (the protocols' box size)."""
    length, width = EGO_SIZE
    ego = np.array([[0.0, 0.0, 0.0, length, width, 1.5, np.pi / 2]])
    draw_boxes(ax, ego, "black", fill=True, alpha=0.5)


def candidate_colours(scores: Optional[np.ndarray], m: int) -> Tuple[np.ndarray, Tuple[float, float]]:
    """(M, 4) RGBA colours of M candidates by score (viridis, low = dark) and the (lo, hi) of the scale; without
    scores every candidate gets the middle colour."""
    plt = matplotlib_pyplot()
    if scores is None or not len(scores):
        return np.tile(plt.cm.viridis(0.5), (m, 1)), (0.0, 1.0)
    lo, hi = float(np.min(scores)), float(np.max(scores))
    span = hi - lo if hi > lo else 1.0
    return plt.cm.viridis((np.asarray(scores) - lo) / span), (lo, hi)


def draw_plans(ax, view: SampleView) -> Optional[Tuple[float, float]]:
    """Anchors (faint), candidates (by score), the GT ego future and the plan, with the colliding steps marked.
    Returns the candidates' score range when they have scores (for a colour bar), else None."""
    origin = np.zeros((1, 2))
    if view.anchors is not None:
        _lines(ax, _from_origin(np.asarray(view.anchors)), colors="0.6", linewidths=0.6, alpha=0.5)
    span = None
    cands = view.pred.candidates
    if cands is not None and len(cands):
        colours, span = candidate_colours(view.pred.scores, len(cands))
        order = np.argsort(view.pred.scores) if view.pred.scores is not None else np.arange(len(cands))
        # best score drawn last (on top)
        _lines(ax, _from_origin(np.asarray(cands)[order]), colors=colours[order], linewidths=1.0, alpha=0.8)
        span = span if view.pred.scores is not None else None
    gt, mask = view.gt.ego_fut, view.gt.ego_fut_mask
    ax.plot(*np.vstack([origin, gt[mask]]).T, "o-", color="tab:green", ms=3, lw=1.5, label="GT ego future")
    plan = view.pred.plan
    ax.plot(*np.vstack([origin, plan]).T, "o-", color="tab:red", ms=3, lw=2.0, label="plan")
    if view.score.collides is not None and view.score.collides.any():
        first = int(np.argmax(view.score.collides))
        if first < len(view.gt.fut_boxes):  # every GT box at the first colliding step (the protocol selects some)
            draw_boxes(ax, view.gt.fut_boxes[first], "red", fill=False, alpha=0.3, lw=0.6)
        hit = plan[view.score.collides]
        ax.plot(hit[:, 0], hit[:, 1], "X", color="red", mec="black", ms=9, label=f"collides ({view.col_key})")
    if view.score.gt_collides is not None and view.score.gt_collides.any():
        hit = gt[view.score.gt_collides]
        ax.plot(hit[:, 0], hit[:, 1], "s", mfc="none", mec="tab:green", ms=8, label="GT collides (gt_col)")
    return span


def title_of(view: SampleView) -> str:
    """Token, scene, command, protocol, the sample's L2 average and colliding steps."""
    s = view.score
    head = f"{view.gt.scene_name}  {view.gt.token[:12]}  command {COMMAND_NAMES[view.command]}"
    if s.l2 is None:
        return f"{head}\n{view.protocol}: not evaluated ({s.skip_reason})"
    steps = ",".join(f"{0.5 * (j + 1):.1f}" for j in np.nonzero(s.collides)[0]) if s.collides is not None else ""
    col = f"collides at {steps} s" if steps else "no collision"
    return f"{head}\n{view.protocol}: L2 avg {s.l2_avg:.2f} m (3 s: {s.l2[-1]:.2f} m), {col} [{view.col_key}]"


def draw_bev(ax, view: SampleView) -> Optional[Tuple[float, float]]:
    """The whole BEV of one sample on ``ax``; returns the candidates' score range (or None)."""
    draw_map(ax, view)
    draw_agents(ax, view)
    draw_ego(ax)
    span = draw_plans(ax, view)
    ax.set_xlim(*X_RANGE)
    ax.set_ylim(*Y_RANGE)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, right)", fontsize=8)
    ax.set_ylabel("y (m, forward)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.set_title(title_of(view), fontsize=8)
    return span


def bev_figure(view: SampleView, size: float = 6.0):
    """A matplotlib figure with the BEV, its legend and (with scored candidates) a colour bar of the scores."""
    plt = matplotlib_pyplot()
    fig, ax = plt.subplots(figsize=(size * 0.9, size))
    span = draw_bev(ax, view)
    ax.legend(loc="lower right", fontsize=7)
    if span is not None:
        from matplotlib.cm import ScalarMappable
        from matplotlib.colors import Normalize

        bar = fig.colorbar(ScalarMappable(Normalize(*span), plt.cm.viridis), ax=ax, fraction=0.04, pad=0.02)
        bar.set_label("candidate score", fontsize=7)
        bar.ax.tick_params(labelsize=6)
    fig.tight_layout()
    return fig
