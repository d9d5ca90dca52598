"""Scene-level bootstrap 95 % intervals of the planning figures, from each protocol's per-sample values.

Every published L2 / collision figure of a protocol is a mean over its evaluated samples of one per-sample value
(the card's convention at the reported step k): ``at_t`` -> the value at step k; ``avg_up_to_t`` -> the mean of
steps 1..k; ``any_up_to_t`` -> whether any of steps 1..k is set; ``avg`` = the mean of the 1 / 2 / 3 s values.
(:func:`figure_values`; the reference-exact point values stay those of ``PlanningResult.table()``.)

The bootstrap resamples **scenes** with replacement (a scene's frames stay together, since frames of one drive are
strongly correlated): resample b draws scene s ``W[b, s]`` times, ``W`` (B, S) one multinomial count matrix
(:func:`resample_counts`, numpy ``default_rng(seed)``). A figure of resample b is then
``(W[b] @ scene_sums) / (W[b] @ scene_counts)``: the mean over the resampled samples, computed from per-scene sums
in one matrix product (no loop over resamples or samples). Per-command figures use the same draws with the sums and
counts of that command's samples; a resample without any sample of a group is left out of that group's interval
(``resamples_defined``). The interval is the percentile one: the 2.5th and 97.5th percentiles of the B values.
A paired comparison bootstraps the per-sample differences of two runs the same way (:func:`paired_intervals`).
"""
from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import pandas as pd

from ddeval.metrics.planning_results import COLUMNS, REPORT_KEYS, convention_of
from ddeval.metrics.protocols import PlanningProtocol
from ddeval.vocab import COMMANDS

DEFAULT_RESAMPLES = 1000
DEFAULT_SEED = 0
LEVEL = 0.95
#: Below this many scenes the percentile interval is crude (two scenes: three distinct resamples, the interval runs
#: from one scene's value to the other's; measured on subsets of a 150-scene val, the width follows 1 / sqrt(S)
#: within about 5 % from 10-20 scenes on, and is about a third of that at 2: docs/scoring.md).
FEW_SCENES = 10


def method_block(resamples: int, seed: int) -> Dict[str, Any]:
    """metrics.json's ``bootstrap`` block: what the intervals are."""
    return {"method": "scene-level nonparametric bootstrap, percentile interval", "unit": "scene",
            "resamples": int(resamples), "seed": int(seed), "level": LEVEL, "rng": "numpy.random.default_rng(seed)"
            ".multinomial(S, [1/S]*S, size=B): resample b draws scene s W[b, s] times",
            "statistic": "mean over the resampled evaluated samples of the protocol's per-sample value "
                         "(its convention at 1 / 2 / 3 s; avg = mean of the three), from per-scene sums",
            "groups": "per command with the same draws; a resample without a sample of the group is left out"}


def few_scenes_note(scenes: int) -> str:
    """"" or the warning that interval headers carry when the bootstrap has fewer than :data:`FEW_SCENES` scenes."""
    if scenes >= FEW_SCENES:
        return ""
    return (f"; only {scenes} scene(s): below {FEW_SCENES} the interval is crude and narrower than 1/sqrt(scenes) "
            "predicts (docs/scoring.md)")


# ------------------------------------------------------------------------------------------- per-sample values
def step_values(frame: pd.DataFrame, key: str, horizon: int) -> np.ndarray:
    """(n, T) float64 per-step values of ``key`` ("L2" or a flag) of the evaluated rows of a per-sample frame."""
    rows = frame[frame["evaluated"].astype(bool)]
    return rows[[f"{key}_{j}" for j in range(1, horizon + 1)]].to_numpy(dtype=np.float64)


def column_values(card: PlanningProtocol, key: str, values: np.ndarray) -> np.ndarray:
    """(n, 4) per-sample values whose means are the figure's 1 / 2 / 3 s and avg (module docstring)."""
    conv = convention_of(card, key)
    cols = []
    for k in card.report_steps:
        if conv == "at_t":
            cols.append(values[:, k - 1])
        elif conv == "any_up_to_t" and key != "L2":
            cols.append((values[:, :k] != 0).any(1).astype(np.float64))
        else:
            cols.append(values[:, :k].mean(1))
    out = np.stack(cols, 1)
    return np.concatenate([out, out.mean(1, keepdims=True)], 1)


def figure_keys(card: PlanningProtocol, frame: pd.DataFrame) -> List[str]:
    """"L2" and the reported collision counters the per-sample frame carries, in table order."""
    return ["L2"] + [k for k in REPORT_KEYS if f"{k}_1" in frame.columns]


def figure_values(card: PlanningProtocol, frame: pd.DataFrame) -> Dict[str, np.ndarray]:
    """{key: (n, 4)} per-sample values of every figure over the evaluated rows (n = evaluated samples)."""
    return {k: column_values(card, k, step_values(frame, k, card.horizon)) for k in figure_keys(card, frame)}


# ----------------------------------------------------------------------------------------------- resampling
def resample_counts(num_scenes: int, resamples: int, seed: int) -> np.ndarray:
    """(B, S) int64: how often resample b draws scene s (each row sums to S)."""
    rng = np.random.default_rng(seed)
    return rng.multinomial(num_scenes, np.full(num_scenes, 1.0 / num_scenes), size=resamples).astype(np.int64)


def scene_index(scenes: Sequence[str]) -> Tuple[np.ndarray, int]:
    """(n,) scene ids 0..S-1 in order of first appearance, and S."""
    _, first, inverse = np.unique(np.asarray(scenes, dtype=object).astype(str), return_index=True,
                                  return_inverse=True)
    order = np.argsort(np.argsort(first))  # ids by first appearance, so the ids do not depend on token names
    return order[inverse].astype(np.int64), len(first)


def resampled_means(values: np.ndarray, scene: np.ndarray, counts: np.ndarray,
                    select: Optional[np.ndarray] = None) -> np.ndarray:
    """(B, C) mean of ``values`` (n, C) over each resample's samples (rows ``select`` only); NaN where a resample
    has none of them."""
    s = counts.shape[1]
    keep = np.ones(len(values), dtype=bool) if select is None else np.asarray(select, dtype=bool)
    sums = np.zeros((s, values.shape[1]))
    np.add.at(sums, scene[keep], values[keep])
    n = np.bincount(scene[keep], minlength=s).astype(np.float64)
    num, den = counts @ sums, counts @ n
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den[:, None] > 0, num / np.where(den > 0, den, 1.0)[:, None], np.nan)


def percentile_interval(stats: np.ndarray) -> Dict[str, Any]:
    """{"lo", "hi": per column, "resamples_defined"} from (B, C) resampled values (NaN rows left out)."""
    ok = ~np.isnan(stats).any(1)
    if not ok.any():
        nan = [float("nan")] * stats.shape[1]
        return {"lo": nan, "hi": nan, "resamples_defined": 0}
    lo, hi = np.percentile(stats[ok], [100 * (1 - LEVEL) / 2, 100 * (1 + LEVEL) / 2], axis=0)
    return {"lo": [float(v) for v in lo], "hi": [float(v) for v in hi], "resamples_defined": int(ok.sum())}


# ------------------------------------------------------------------------------------------------ the figures
def event_counts(card: PlanningProtocol, flags: np.ndarray) -> Dict[str, Any]:
    """Collision events of one counter: samples with a hit at each report step, and at any step up to it."""
    f = flags != 0
    return {"at_t": [int(f[:, k - 1].sum()) for k in card.report_steps],
            "any_up_to_t": [int(f[:, :k].any(1).sum()) for k in card.report_steps], "samples": int(len(f))}


def planning_events(card: PlanningProtocol, frame: pd.DataFrame) -> Dict[str, Any]:
    """{counter: :func:`event_counts`} of every reported collision counter over the evaluated rows of a per-sample
    frame (what ``ddeval score`` records with or without the bootstrap)."""
    return {k: event_counts(card, step_values(frame, k, card.horizon)) for k in figure_keys(card, frame) if k != "L2"}


def format_events(events: Mapping[str, Any]) -> str:
    """"collision events [obj_box_col]: 0 of 69 samples at 1 s, 1 of 69 at 2 s, 1 of 69 at 3 s; ..." (a hit at that
    step)."""
    parts = []
    for key, ev in events.items():
        n = f"{ev['samples']:,}"
        steps = [f"{c:,} of {n}{' samples' if j == 0 else ''} at {s[:-1]} s" for j, (c, s) in
                 enumerate(zip(ev["at_t"], COLUMNS))]
        parts.append(f"[{key}]: " + ", ".join(steps))
    return "collision events (samples with a hit at that step) " + "; ".join(parts) if parts else ""


def group_selects(frame: pd.DataFrame) -> Dict[str, np.ndarray]:
    """{"all", "command=right", ...}: (n,) bool over the evaluated rows."""
    rows = frame[frame["evaluated"].astype(bool)]
    out = {"all": np.ones(len(rows), dtype=bool)}
    if "command" in rows.columns:
        for name in COMMANDS:
            out[f"command={name}"] = (rows["command"] == name).to_numpy()
    return out


def protocol_intervals(card: PlanningProtocol, frame: pd.DataFrame, resamples: int = DEFAULT_RESAMPLES,
                       seed: int = DEFAULT_SEED, values: Optional[Dict[str, np.ndarray]] = None) -> Dict[str, Any]:
    """The 95 % intervals of every figure of one protocol (and per command) from its per-sample frame (needs its
    ``scene_token`` column), with the collision event counts. ``values``: other per-sample figure values of the
    frame's evaluated rows to bootstrap ({key: (n, 4)}, e.g. the mean over test seeds; default its own)."""
    rows = frame[frame["evaluated"].astype(bool)]
    scene, s = scene_index(rows["scene_token"].tolist())
    counts = resample_counts(s, resamples, seed) if s else np.zeros((resamples, 0), dtype=np.int64)
    own = values is None
    values = figure_values(card, frame) if own else values
    out: Dict[str, Any] = {"scenes": s, "samples": int(len(rows)), "columns": list(COLUMNS), "groups": {}}
    flags = {k: step_values(frame, k, card.horizon) for k in values if k != "L2"} if own else {}
    for group, sel in group_selects(frame).items():
        entry: Dict[str, Any] = {"samples": int(sel.sum())}
        for key, v in values.items():
            fig = percentile_interval(resampled_means(v, scene, counts, sel) if sel.any() else
                                      np.full((1, v.shape[1]), np.nan))
            fig["mean"] = [float(x) for x in v[sel].mean(0)] if sel.any() else [float("nan")] * v.shape[1]
            if key in flags:
                fig["events"] = event_counts(card, flags[key][sel])
            entry[key] = fig
        out["groups"][group] = entry
    return out


def paired_intervals(card: PlanningProtocol, a: pd.DataFrame, b: pd.DataFrame, resamples: int = DEFAULT_RESAMPLES,
                     seed: int = DEFAULT_SEED) -> Dict[str, Any]:
    """A minus B per sample (same evaluated samples, in the same order: the caller checks), its mean and paired
    scene-bootstrap 95 % interval per figure, and whether the interval excludes 0."""
    rows = a[a["evaluated"].astype(bool)]
    scene, s = scene_index(rows["scene_token"].tolist())
    counts = resample_counts(s, resamples, seed)
    va, vb = figure_values(card, a), figure_values(card, b)
    out: Dict[str, Any] = {"scenes": s, "samples": int(len(rows)), "columns": list(COLUMNS), "figures": {}}
    for key in va:
        if key not in vb:
            continue
        d = va[key] - vb[key]
        fig = percentile_interval(resampled_means(d, scene, counts))
        fig["mean"] = [float(x) for x in d.mean(0)]
        fig["a"], fig["b"] = [float(x) for x in va[key].mean(0)], [float(x) for x in vb[key].mean(0)]
        fig["distinguishable"] = [bool(lo > 0 or hi < 0) for lo, hi in zip(fig["lo"], fig["hi"])]
        out["figures"][key] = fig
    return out
