"""Seeded, deterministic k-means (k-means++ init, Lloyd, Hartigan refinement) in float64 numpy.

The objective is the usual inertia: the sum over samples of the squared Euclidean distance to the nearest
centre, in the units of the data (for anchors: metres squared). The algorithm, per restart:

1. greedy k-means++ seeding (the candidate-sampling variant with ``2 + floor(ln K)`` trials per centre);
2. Lloyd iterations (assign to the nearest centre, move centres to the means) until no label changes, the
   squared centre shift falls to ``tol`` times the mean per-feature variance, or ``max_iter`` is reached;
   an empty cluster is re-seeded at the point farthest from its centre;
3. optional Hartigan refinement: single-point moves that lower the objective exactly
   (gain = n_a/(n_a-1)·|x-c_a|² − n_b/(n_b+1)·|x-c_b|²), applied in batches whose moves touch disjoint
   clusters (so the gains add up exactly), interleaved with Lloyd steps, until no move helps or
   ``refine_iter`` rounds have run. A Hartigan-stable partition is also Lloyd-stable, so this only ever
   improves on plain Lloyd from the same seeding.

4. "breathing" (after Fritzke, *Breathing K-Means*, 2021): add m centres inside the clusters with the largest
   error, re-converge, remove the m centres whose loss costs least, re-converge and refine; keep the result
   only if the inertia went down, else try again with m - 1, until m = 0 (m starts at ``breathe``, default 5).
   These global moves escape local optima that restarts alone leave, and they can only lower the inertia.

The best of the ``n_init`` restarts (lowest inertia) is returned. Restart ``i`` draws from
``numpy.random.SeedSequence(seed).spawn(n_init)[i]``, and every reduction is done in a fixed order, so the same
data, seed and settings give bit-identical centres on the same machine and numpy/BLAS build.

Distances are computed in row chunks (``||x||² − 2x·c + ||c||²`` on centred data), so memory stays bounded for
~1e6 samples and K = 900.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from ddeval.errors import InputError

#: Largest number of (sample, centre) distance entries held in memory at once (about 32 MB of float64).
_CHUNK_ENTRIES = 1 << 22
#: Moves whose exact gain is below this fraction of the mean squared distance are treated as ties.
_GAIN_EPS = 1e-12


@dataclass(frozen=True)
class KMeansResult:
    """Outcome of :func:`kmeans`.

    Attributes:
        centers: (K, D) float64 cluster centres, in the units and frame of the input.
        labels: (N,) int64 index of the nearest centre of each sample.
        inertia: sum of squared distances of the samples to their nearest centre (units²).
        counts: (K,) int64 samples per cluster.
        n_iter: Lloyd, refinement and breathing rounds run by the winning restart.
        best_restart: index of the winning restart (0-based).
        restart_inertia: (n_init,) final inertia of every restart, in restart order.
    """

    centers: np.ndarray
    labels: np.ndarray
    inertia: float
    counts: np.ndarray
    n_iter: int
    best_restart: int
    restart_inertia: np.ndarray


def kmeans(
    data: np.ndarray,
    k: int,
    *,
    seed: int = 0,
    n_init: int = 10,
    max_iter: int = 300,
    tol: float = 1e-4,
    refine_iter: int = 100,
    breathe: int = 5,
    progress: bool = False,
    desc: str = "k-means",
) -> KMeansResult:
    """Cluster ``data`` into ``k`` groups; best of ``n_init`` seeded restarts.

    Args:
        data: (N, D) samples (any real dtype; computed in float64).
        k: number of clusters, 1 <= k <= number of distinct samples.
        seed: root seed; restarts use independent child streams of it.
        n_init: number of restarts.
        max_iter: cap on Lloyd iterations per restart.
        tol: Lloyd stops once the summed squared centre shift is <= tol * mean(var(data, axis=0)).
        refine_iter: cap on Hartigan refinement rounds per restart (0 disables refinement).
        breathe: initial number of centres added and removed per "breathing" step of every restart
            (0 disables breathing; see :func:`_breathe`).
        progress: show a tqdm bar over restarts.
        desc: label of the progress bar.

    Returns:
        :class:`KMeansResult` of the restart with the lowest inertia (the first one on ties).

    Raises:
        InputError: for a bad shape, non-finite values, or fewer (distinct) samples than clusters.
    """
    x = _validate(data, k, n_init)
    mean = x.mean(axis=0)
    xc = x - mean  # centring keeps the expanded distance formula accurate
    x_sq = np.einsum("ij,ij->i", xc, xc)
    tol_abs = float(tol) * float(np.mean(np.var(xc, axis=0)))
    streams = np.random.SeedSequence(seed).spawn(n_init)
    best: Optional[Tuple[np.ndarray, np.ndarray, float, int]] = None
    inertias = np.empty(n_init)
    best_idx = 0
    for i in _progress(range(n_init), progress, desc):
        rng = np.random.default_rng(streams[i])
        centers, labels, inertias[i], n_iter = _single_run(xc, x_sq, k, rng, max_iter, tol_abs, refine_iter,
                                                           breathe)
        if best is None or inertias[i] < best[2]:
            best, best_idx = (centers, labels, float(inertias[i]), n_iter), i
    assert best is not None
    centers, labels, inertia, n_iter = best
    counts = np.bincount(labels, minlength=k).astype(np.int64)
    return KMeansResult(centers + mean, labels, inertia, counts, n_iter, best_idx, inertias)


def inertia(data: np.ndarray, centers: np.ndarray) -> float:
    """Sum over samples of the squared distance to the nearest of ``centers``.

    Args:
        data: (N, D) samples. centers: (K, D).

    Returns:
        the k-means objective (units²), with exact differences for the final sum.
    """
    x = np.asarray(data, dtype=np.float64)
    c = np.asarray(centers, dtype=np.float64)
    labels, _ = assign(x, c)
    return _inertia(x, c, labels)


def assign(data: np.ndarray, centers: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Nearest centre of every sample, in bounded-memory chunks.

    Args:
        data: (N, D) samples. centers: (K, D) centres.

    Returns:
        labels (N,) int64 and squared distances (N,) float64 to that centre (clipped at 0).
    """
    x = np.asarray(data, dtype=np.float64)
    c = np.asarray(centers, dtype=np.float64)
    return _nearest(x, np.einsum("ij,ij->i", x, x), c)


# ----------------------------------------------------------------------------------------------------------------
# one restart


def _single_run(
    x: np.ndarray, x_sq: np.ndarray, k: int, rng: np.random.Generator, max_iter: int, tol_abs: float,
    refine_iter: int, breathe: int,
) -> Tuple[np.ndarray, np.ndarray, float, int]:
    """Seed, run Lloyd, refine, breathe. Returns centres (K, D), labels (N,), inertia, rounds run."""
    centers = _kmeanspp(x, x_sq, k, rng)
    centers, labels, n_iter = _lloyd(x, x_sq, centers, max_iter, tol_abs)
    if refine_iter > 0:
        centers, labels, n_ref = _refine(x, x_sq, centers, labels, refine_iter, tol_abs)
        n_iter += n_ref
    err = _inertia(x, centers, labels)
    if breathe > 0 and 1 < k < len(x):
        centers, labels, err, n_b = _breathe(x, x_sq, centers, labels, err, breathe, rng, max_iter, tol_abs,
                                             refine_iter)
        n_iter += n_b
    return centers, labels, err, n_iter


def _kmeanspp(x: np.ndarray, x_sq: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Greedy k-means++ seeding: (K, D) centres chosen among the samples."""
    n = len(x)
    n_trials = 2 + int(np.log(k))
    centers = np.empty((k, x.shape[1]))
    first = int(rng.integers(n))
    centers[0] = x[first]
    closest = np.maximum(_sq_dist(x, x_sq, x[first:first + 1], x_sq[first:first + 1])[:, 0], 0.0)
    potential = float(closest.sum())
    for c in range(1, k):
        if potential <= 0.0:
            raise _too_few_distinct(x, k)
        cum = np.cumsum(closest)
        cand = np.searchsorted(cum, rng.random(n_trials) * cum[-1], side="right")
        cand = np.minimum(cand, n - 1)
        d_cand = np.maximum(_sq_dist(x, x_sq, x[cand], x_sq[cand]), 0.0)
        np.minimum(d_cand, closest[:, None], out=d_cand)
        pots = d_cand.sum(axis=0)
        best = int(np.argmin(pots))
        closest, potential = d_cand[:, best].copy(), float(pots[best])
        centers[c] = x[cand[best]]
    return centers


def _lloyd(
    x: np.ndarray, x_sq: np.ndarray, centers: np.ndarray, max_iter: int, tol_abs: float,
    labels: Optional[np.ndarray] = None,
) -> Tuple[np.ndarray, np.ndarray, int]:
    """Lloyd iterations from ``centers`` (and their current ``labels``, if known).

    Stops when no label changes, the squared centre shift is <= ``tol_abs``, or after ``max_iter`` steps.
    Returns centres, labels consistent with them (every sample at a nearest centre), iterations run.
    """
    k = len(centers)
    labels = np.full(len(x), -1, dtype=np.int64) if labels is None else labels
    n_iter = 0
    for n_iter in range(1, max_iter + 1):
        new_labels, d_own = _nearest(x, x_sq, centers)
        if np.array_equal(new_labels, labels):
            return centers, labels, n_iter
        new_centers, labels = _update_centers(x, new_labels, d_own, k)
        shift = float(((new_centers - centers) ** 2).sum())
        centers = new_centers
        if shift <= tol_abs:
            break
    labels, _ = _nearest(x, x_sq, centers)
    centers, labels = _update_centers(x, labels, None, k)
    return centers, labels, n_iter


def _nearest(x: np.ndarray, x_sq: np.ndarray, centers: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Labels (N,) of the nearest centre and squared distances (N,) to it (chunked, expanded formula).

    A sample keeps the lowest index among tied centres.
    """
    c_sq = np.einsum("ij,ij->i", centers, centers)
    neg2c = -2.0 * centers.T
    labels = np.empty(len(x), dtype=np.int64)
    dist = np.empty(len(x))
    buf = np.empty((min(len(x), _CHUNK_ENTRIES // max(len(centers), 1) or 1), len(centers)))
    for sl in _chunks(len(x), len(centers)):
        d2 = np.matmul(x[sl], neg2c, out=buf[: sl.stop - sl.start])  # reused buffer: no page faults per chunk
        d2 += c_sq[None, :]
        labels[sl] = np.argmin(d2, axis=1)
        dist[sl] = np.maximum(d2[np.arange(len(d2)), labels[sl]] + x_sq[sl], 0.0)
    return labels, dist


def _update_centers(
    x: np.ndarray, labels: np.ndarray, d_own: Optional[np.ndarray], k: int,
) -> Tuple[np.ndarray, np.ndarray]:
    """Cluster means (K, D); empty clusters take the samples farthest from their centres."""
    counts = np.bincount(labels, minlength=k)
    if np.any(counts == 0):
        labels = _fill_empty(x, labels, d_own, counts, k)
        counts = np.bincount(labels, minlength=k)
    sums = np.stack([np.bincount(labels, weights=x[:, j], minlength=k) for j in range(x.shape[1])], axis=1)
    return sums / counts[:, None], labels


def _fill_empty(
    x: np.ndarray, labels: np.ndarray, d_own: Optional[np.ndarray], counts: np.ndarray, k: int,
) -> np.ndarray:
    """Move, for every empty cluster, one far sample (from a cluster of size > 1) into it."""
    labels = labels.copy()
    if d_own is None:
        sums = np.stack([np.bincount(labels, weights=x[:, j], minlength=k) for j in range(x.shape[1])], axis=1)
        means = sums / np.maximum(counts, 1)[:, None]
        d_own = ((x - means[labels]) ** 2).sum(axis=1)
    order = np.argsort(-d_own, kind="stable")
    counts = counts.copy()
    empty = list(np.flatnonzero(counts == 0))
    for p in order:
        if not empty:
            break
        if counts[labels[p]] > 1:
            counts[labels[p]] -= 1
            labels[p] = empty.pop(0)
            counts[labels[p]] += 1
    if empty:
        raise _too_few_distinct(x, k)
    return labels


def _refine(
    x: np.ndarray, x_sq: np.ndarray, centers: np.ndarray, labels: np.ndarray, max_rounds: int, tol_abs: float,
) -> Tuple[np.ndarray, np.ndarray, int]:
    """Hartigan single-point moves, each batch followed by Lloyd steps back to a Lloyd-stable partition."""
    k = len(centers)
    eps = _GAIN_EPS * max(float(x_sq.mean()), 1e-300)
    rounds = 0
    while rounds < max_rounds:
        centers, labels, n_lloyd = _lloyd(x, x_sq, centers, max_rounds - rounds, tol_abs, labels)
        rounds += n_lloyd
        counts = np.bincount(labels, minlength=k)
        gain, target = _move_gains(x, x_sq, centers, labels, counts)
        accepted = _all_moves(x, centers, labels, gain, target, eps)
        if accepted is None:
            moves = _disjoint_moves(x, centers, labels, counts, gain, target, eps)
            if not moves:
                break
            labels = labels.copy()
            for p, b in moves:
                labels[p] = b
            centers, labels = _update_centers(x, labels, None, k)
        else:
            centers, labels = accepted
        rounds += 1
    return centers, labels, rounds


def _move_gains(
    x: np.ndarray, x_sq: np.ndarray, centers: np.ndarray, labels: np.ndarray, counts: np.ndarray,
) -> Tuple[np.ndarray, np.ndarray]:
    """Per sample: the best Hartigan gain (N,) (objective decrease of a single move) and its target (N,)."""
    n = len(x)
    c_sq = np.einsum("ij,ij->i", centers, centers)
    grow = counts / (counts + 1.0)
    shrink = np.where(counts > 1, counts / np.maximum(counts - 1.0, 1.0), 0.0)
    gain, target = np.empty(n), np.empty(n, dtype=np.int64)
    neg2c = -2.0 * centers.T
    buf = np.empty((min(n, _CHUNK_ENTRIES // max(len(centers), 1) or 1), len(centers)))
    for sl in _chunks(n, len(centers)):
        d2 = np.matmul(x[sl], neg2c, out=buf[: sl.stop - sl.start])
        d2 += x_sq[sl, None]
        d2 += c_sq[None, :]
        np.maximum(d2, 0.0, out=d2)
        rows = np.arange(len(d2))
        own = labels[sl]
        d_own = d2[rows, own]
        d2 *= grow[None, :]
        d2[rows, own] = np.inf
        target[sl] = np.argmin(d2, axis=1)
        gain[sl] = shrink[own] * d_own - d2[rows, target[sl]]
    return gain, target


def _all_moves(
    x: np.ndarray, centers: np.ndarray, labels: np.ndarray, gain: np.ndarray, target: np.ndarray, eps: float,
) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """Apply every improving move at once; keep the result only if the exact inertia went down.

    Returns the new (centres, labels), or None when there is at most one candidate or the batch did not help.
    """
    cand = gain > eps
    if int(cand.sum()) < 2:
        return None
    new_labels = np.where(cand, target, labels)
    if np.any(np.bincount(new_labels, minlength=len(centers)) == 0):
        return None
    new_centers, new_labels = _update_centers(x, new_labels, None, len(centers))
    before = _inertia(x, centers, labels)
    if _inertia(x, new_centers, new_labels) < before - eps:
        return new_centers, new_labels
    return None


def _disjoint_moves(
    x: np.ndarray, centers: np.ndarray, labels: np.ndarray, counts: np.ndarray, gain: np.ndarray,
    target: np.ndarray, eps: float,
) -> list:
    """Greedy pick of improving moves (sample, target) that touch pairwise-disjoint clusters.

    Gains are re-checked with exact differences before a move is accepted.
    """
    cand = np.flatnonzero(gain > eps)
    if len(cand) == 0:
        return []
    cand = cand[np.argsort(-gain[cand], kind="stable")][: 4 * len(centers)]
    used = np.zeros(len(centers), dtype=bool)
    moves = []
    for p in cand:
        a, b = int(labels[p]), int(target[p])
        if used[a] or used[b] or counts[a] < 2:
            continue
        d_a = float(((x[p] - centers[a]) ** 2).sum())
        d_b = float(((x[p] - centers[b]) ** 2).sum())
        if counts[a] / (counts[a] - 1.0) * d_a - counts[b] / (counts[b] + 1.0) * d_b > eps:
            moves.append((int(p), b))
            used[a] = used[b] = True
    return moves


# ----------------------------------------------------------------------------------------------------------------
# breathing (global moves on the best restart)


def _breathe(
    x: np.ndarray, x_sq: np.ndarray, centers: np.ndarray, labels: np.ndarray, err: float, m0: int,
    rng: np.random.Generator, max_iter: int, tol_abs: float, refine_iter: int,
) -> Tuple[np.ndarray, np.ndarray, float, int]:
    """Breathing steps from a converged solution; returns the best (centres, labels, inertia, rounds)."""
    k = len(centers)
    m = min(m0, k - 1, len(x) - k)
    rounds = 0
    while m > 0:
        grown = np.concatenate([centers, _split_points(x, centers, labels, m, rng)])
        grown, g_labels, n1 = _lloyd(x, x_sq, grown, max_iter, tol_abs)
        keep = _keep_after_removal(x, x_sq, grown, g_labels, m)
        shrunk, s_labels, n2 = _lloyd(x, x_sq, grown[keep], max_iter, tol_abs)
        n3 = 0
        if refine_iter > 0:
            shrunk, s_labels, n3 = _refine(x, x_sq, shrunk, s_labels, refine_iter, tol_abs)
        rounds += n1 + n2 + n3
        new_err = _inertia(x, shrunk, s_labels)
        if new_err < err * (1.0 - 1e-12):
            centers, labels, err = shrunk, s_labels, new_err
        else:
            m -= 1
    return centers, labels, err, rounds


def _split_points(
    x: np.ndarray, centers: np.ndarray, labels: np.ndarray, m: int, rng: np.random.Generator,
) -> np.ndarray:
    """(m, D) new centres: one sample, drawn with probability ∝ d², inside each of the m worst clusters."""
    d_own = ((x - centers[labels]) ** 2).sum(axis=1)
    sse = np.bincount(labels, weights=d_own, minlength=len(centers))
    worst = np.argsort(-sse, kind="stable")[:m]
    new = np.empty((m, x.shape[1]))
    for i, j in enumerate(worst):
        members = np.flatnonzero(labels == j)
        w = d_own[members]
        p = members[int(np.argmax(w))] if w.sum() <= 0 else members[
            min(int(np.searchsorted(np.cumsum(w), rng.random() * w.sum(), side="right")), len(members) - 1)]
        new[i] = x[p]
    return new


def _keep_after_removal(
    x: np.ndarray, x_sq: np.ndarray, centers: np.ndarray, labels: np.ndarray, m: int,
) -> np.ndarray:
    """Indices of the centres kept when the m least useful ones are removed.

    Utility of a centre = increase of the inertia if it alone were removed (its samples move to their second
    nearest centre). Removal is greedy by lowest utility; the nearest neighbour of a removed centre is frozen
    (not removable in this step), so two neighbouring centres are not both taken away.
    """
    k = len(centers)
    utility = np.zeros(k)
    c_sq = np.einsum("ij,ij->i", centers, centers)
    for sl in _chunks(len(x), k):
        d2 = np.maximum(_sq_dist(x[sl], x_sq[sl], centers, c_sq), 0.0)
        two = np.partition(d2, 1, axis=1)[:, :2]
        utility += np.bincount(labels[sl], weights=two[:, 1] - two[:, 0], minlength=k)
    cc = np.maximum(_sq_dist(centers, c_sq, centers, c_sq), 0.0)
    np.fill_diagonal(cc, np.inf)
    frozen = np.zeros(k, dtype=bool)
    removed = []
    for j in np.argsort(utility, kind="stable"):
        if len(removed) == m:
            break
        if frozen[j]:
            continue
        removed.append(j)
        frozen[j] = True
        frozen[int(np.argmin(cc[j]))] = True
    if len(removed) < m:  # freezing left too few candidates: take the next lowest utilities
        rest = [j for j in np.argsort(utility, kind="stable") if j not in removed]
        removed += rest[: m - len(removed)]
    return np.setdiff1d(np.arange(k), np.asarray(removed, dtype=np.int64))


# ----------------------------------------------------------------------------------------------------------------
# helpers


def _validate(data: np.ndarray, k: int, n_init: int) -> np.ndarray:
    """(N, D) float64 contiguous copy of ``data`` after shape / finiteness / count checks."""
    x = np.ascontiguousarray(np.asarray(data, dtype=np.float64))
    if x.ndim != 2 or x.shape[1] == 0:
        raise InputError("k-means data", "a 2-D array (N samples, D features)", f"shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise InputError("k-means data", "finite values", f"{int((~np.isfinite(x)).sum())} NaN/inf entries",
                         "drop or fix the non-finite samples before clustering")
    if int(k) < 1 or int(n_init) < 1:
        raise InputError("k-means settings", "k >= 1 and n_init >= 1", f"k={k}, n_init={n_init}")
    if len(x) < k:
        raise InputError("k-means data", f"at least K={k} samples", f"{len(x)} samples",
                         "use a smaller K or more data")
    return x


def _too_few_distinct(x: np.ndarray, k: int) -> InputError:
    n_distinct = len(np.unique(x, axis=0))
    return InputError("k-means data", f"at least K={k} distinct samples", f"{n_distinct} distinct samples",
                      "use a smaller K or more data")


def _sq_dist(x: np.ndarray, x_sq: np.ndarray, c: np.ndarray, c_sq: np.ndarray) -> np.ndarray:
    """(n, m) squared distances by the expanded formula (may be slightly negative; callers clip)."""
    d2 = x @ c.T
    d2 *= -2.0
    d2 += x_sq[:, None]
    d2 += c_sq[None, :]
    return d2


def _chunks(n: int, k: int):
    """Row slices of at most ``_CHUNK_ENTRIES / k`` rows covering ``range(n)``."""
    step = max(1, _CHUNK_ENTRIES // max(k, 1))
    for start in range(0, n, step):
        yield slice(start, min(n, start + step))


def _inertia(x: np.ndarray, centers: np.ndarray, labels: np.ndarray) -> float:
    """Exact sum of squared differences to the assigned centres."""
    total = 0.0
    for sl in _chunks(len(x), 8):
        diff = x[sl] - centers[labels[sl]]
        total += float(np.einsum("ij,ij->", diff, diff))
    return total


def _progress(it, enabled: bool, desc: str):
    """Wrap ``it`` in a tqdm bar when enabled (and tqdm is installed)."""
    if not enabled:
        return it
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is an install requirement
        return it
    return tqdm(it, desc=desc, leave=False)
