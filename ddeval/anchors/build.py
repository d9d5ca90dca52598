"""Cluster the extracted groups and shape the centres into the anchors the model loads (spec/model.md §0.8).

* plan: (3, K, 6, 2) absolute ego waypoints per command, lidar frame, m.
* motion: (10, K, 12, 2) agent-frame waypoints per class (relative to the agent, x along its heading), m.
* det: (K, 11) ``[x, y, z, 1, 1, 1, 1, 0, 0, 0, 0]`` = centre, log-sizes 1 (e¹ ≈ 2.72 m), sin yaw 1, cos yaw 0
  (heading +y), zero velocity; lidar frame.
* map: (K, 20, 2) straight 8 m segments along +y centred on the cluster centres, lidar frame, m.

Within a group the clusters are put in a canonical order (by the distance of the last waypoint / the centre from
the origin, ties by angle), so the file does not depend on the order in which restarts found them.
A group with fewer samples than K is an error that names the group, its count and K.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, Optional, Tuple

import numpy as np

import ddeval
from ddeval.anchors.extract import Groups
from ddeval.vocab import DT_S
from ddeval.anchors.io import DEFAULT_K, FORMAT_VERSION, expected_shape
from ddeval.anchors.kmeans import KMeansResult, kmeans
from ddeval.errors import InputError

#: Map anchors: points per segment and segment length (m) along +y.
MAP_POINTS = 20
MAP_LENGTH_M = 8.0
#: Fixed det-anchor fields after the centre: log l, log w, log h, sin yaw, cos yaw, vx, vy, vz.
DET_FILL = (1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0)
_FRAME = {"plan": "lidar", "motion": "agent", "det": "lidar", "map": "lidar"}
_HORIZON = {"plan": 6, "motion": 12, "det": None, "map": None}


@dataclass(frozen=True)
class AnchorSet:
    """Anchors of one kind with their metadata and the k-means result of each group."""

    kind: str
    anchors: np.ndarray
    meta: Dict[str, Any]
    groups: Groups
    results: Tuple[KMeansResult, ...]


def build_anchors(
    groups: Groups,
    k: Optional[int] = None,
    *,
    seed: int = 0,
    n_init: int = 10,
    max_iter: int = 300,
    breathe: int = 5,
    source: str = "",
    source_sha256: str = "",
    range_m: Optional[float] = None,
    progress: bool = False,
) -> AnchorSet:
    """Run :func:`ddeval.anchors.kmeans.kmeans` on every group and assemble anchors + metadata.

    Args:
        groups: output of :func:`ddeval.anchors.extract.extract`.
        k: clusters per group (default: 6 plan/motion, 900 det, 100 map).
        seed, n_init, max_iter, breathe: k-means settings (group g uses seed ``seed + g``).
        source, source_sha256: the infos file and its hash, recorded in the metadata.
        range_m: the distance filter used at extraction (recorded for motion/det).
        progress: tqdm bars.

    Raises:
        InputError: a group with fewer samples than K (message names it, its count and K).
    """
    kind = groups.kind
    k = DEFAULT_K[kind] if k is None else int(k)
    _check_counts(groups, k)
    results = []
    for g, (name, data) in enumerate(zip(groups.names, groups.data)):
        flat = data.reshape(len(data), -1)
        res = kmeans(flat, k, seed=seed + g, n_init=n_init, max_iter=max_iter, breathe=breathe,
                     progress=progress, desc=f"{kind}/{name}")
        results.append(res)
    centres = [_canonical_order(r.centers, kind) for r in results]
    anchors = _shape_anchors(kind, centres, groups)
    meta = _meta(kind, k, anchors, groups, tuple(results), seed, n_init, max_iter, breathe, source,
                 source_sha256, range_m)
    return AnchorSet(kind, anchors, meta, groups, tuple(results))


def _check_counts(groups: Groups, k: int) -> None:
    short = {n: c for n, c in groups.counts().items() if c < k}
    if short:
        label = "command" if groups.kind == "plan" else "class" if groups.kind == "motion" else "group"
        listing = ", ".join(f"{label} {n!r}: {c} samples" for n, c in short.items())
        raise InputError(f"{groups.kind} anchors", f"at least K={k} samples in every {label}", listing,
                         "use infos with more samples (e.g. the trainval train split) or a smaller --k; "
                         "ddeval never drops a group silently")


def _canonical_order(centers: np.ndarray, kind: str) -> np.ndarray:
    """Sort (K, D) centres by the distance of their last 2-D point from the origin, ties by its angle."""
    if kind == "det":
        pts = centers[:, :2]
    else:
        pts = centers[:, -2:]
    order = np.lexsort((np.arctan2(pts[:, 1], pts[:, 0]), np.round(np.hypot(pts[:, 0], pts[:, 1]), 9)))
    return centers[order]


def _shape_anchors(kind: str, centres: list, groups: Groups) -> np.ndarray:
    k = len(centres[0])
    if kind == "plan":
        return np.stack([c.reshape(k, 6, 2) for c in centres])
    if kind == "motion":
        return np.stack([c.reshape(k, 12, 2) for c in centres])
    if kind == "det":
        fill = np.broadcast_to(np.asarray(DET_FILL), (k, len(DET_FILL)))
        return np.concatenate([centres[0], fill], axis=1)
    dy = np.linspace(-MAP_LENGTH_M / 2, MAP_LENGTH_M / 2, MAP_POINTS)
    offsets = np.stack([np.zeros(MAP_POINTS), dy], axis=-1)
    return centres[0][:, None, :] + offsets[None]


def _meta(
    kind: str, k: int, anchors: np.ndarray, groups: Groups, results: Tuple[KMeansResult, ...], seed: int,
    n_init: int, max_iter: int, breathe: int, source: str, source_sha256: str, range_m: Optional[float],
) -> Dict[str, Any]:
    assert anchors.shape == expected_shape(kind, k)
    return {
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "k": k,
        "shape": list(anchors.shape),
        "frame": _FRAME[kind],
        "dt": DT_S if _HORIZON[kind] else None,
        "horizon": _HORIZON[kind],
        "groups": list(groups.names),
        "source": source,
        "source_sha256": source_sha256,
        "seed": seed,
        "n_init": n_init,
        "max_iter": max_iter,
        "breathe": breathe,
        "algorithm": "k-means++ (greedy) + Lloyd + Hartigan refinement + breathing, float64, best of n_init",
        "inertia": {n: r.inertia for n, r in zip(groups.names, results)},
        "inertia_units": "m^2 (sum over samples of squared distance over all coordinates)",
        "counts": groups.counts(),
        "selection": dict(groups.stats),
        "range_m": range_m if kind in ("motion", "det") else None,
        "ddeval_version": ddeval.__version__,
    }
