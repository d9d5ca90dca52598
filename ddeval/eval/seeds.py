"""Several predictions files of one run that differ only in the test seed (``ddeval test --seeds``): the mean of
every planning figure over the seeds, their spread, and the scene-bootstrap 95 % interval of the mean.

Files are one run when their meta agree on the model class, checkpoint digest, config file, split and the
resolved config but for ``train.seed`` (which seeds every scene, :func:`ddeval.engine.seeding.scene_seed`); anything
else is refused. Per figure: ``values`` (one [1 s, 2 s, 3 s, avg] per seed, each the protocol's reference-exact
table), ``mean``, ``std`` (over seeds, ddof 1; 0 for one seed), ``min``, ``max``; the interval of the mean resamples
scenes (:mod:`ddeval.eval.bootstrap`) of the per-sample values averaged over the seeds, so it holds the scene
sampling of the seed-averaged figure (the seed spread is reported beside it, not folded in).
"""
from __future__ import annotations

import copy
from typing import Any, Dict, List, Mapping, Sequence

import numpy as np

from ddeval.errors import InputError
from ddeval.eval.bootstrap import COLUMNS, figure_values, few_scenes_note, planning_events, protocol_intervals
from ddeval.metrics.planning_results import PlanningResult

#: Keys of a protocol's seed entry that are not figures.
_NOT_FIGURES = ("interval_of_mean", "events")
#: Meta fields that must agree between the files of one run.
SAME_RUN_FIELDS = ("model_class", "checkpoint_sha256", "config", "split", "num_samples")


def _config_without_seed(meta: Mapping[str, Any]) -> Any:
    cfg = copy.deepcopy(meta.get("config_resolved") or {})
    if isinstance(cfg.get("train"), dict):
        cfg["train"].pop("seed", None)
    return cfg


def seed_of(meta: Mapping[str, Any]) -> Any:
    """The test seed a predictions file was made with (its resolved config's ``train.seed``), or None."""
    return ((meta.get("config_resolved") or {}).get("train") or {}).get("seed")


def check_one_run(metas: Sequence[Mapping[str, Any]], paths: Sequence[str]) -> List[Any]:
    """Refuse files that are not one run with distinct test seeds; returns the seeds."""
    first = metas[0]
    for meta, path in zip(metas[1:], paths[1:]):
        diff = [k for k in SAME_RUN_FIELDS if meta.get(k) != first.get(k)]
        if _config_without_seed(meta) != _config_without_seed(first):
            diff.append("config_resolved (besides train.seed)")
        if diff:
            raise InputError(f"--pred {path}", f"a file of the same run as {paths[0]} (another test seed only)",
                             f"a difference in {diff}", "score the files of each run separately")
    seeds = [seed_of(m) for m in metas]
    if len(set(map(str, seeds))) != len(seeds):
        raise InputError("--pred", "files of distinct test seeds (ddeval test --seeds)", f"seeds {seeds}",
                         "pass each seed's file once")
    return seeds


def _spread(values: np.ndarray) -> Dict[str, Any]:
    """(n_seeds, 4) -> values, mean, std (ddof 1), min, max per column."""
    std = values.std(0, ddof=1) if len(values) > 1 else np.zeros(values.shape[1])
    return {"values": values.tolist(), "mean": values.mean(0).tolist(), "std": std.tolist(),
            "min": values.min(0).tolist(), "max": values.max(0).tolist()}


def seed_block(runs: Sequence[Mapping[str, PlanningResult]], seeds: Sequence[Any], paths: Sequence[str],
               resamples: int, boot_seed: int) -> Dict[str, Any]:
    """metrics.json's ``seeds`` block: per protocol and figure the spread over seeds and (``resamples`` > 0) the
    interval of the mean."""
    out: Dict[str, Any] = {"files": list(paths), "seeds": list(seeds), "protocols": {}}
    for name in runs[0]:
        results = [r[name] for r in runs]
        tables = [r.table() for r in results]
        entry: Dict[str, Any] = {k: _spread(np.array([t[k] for t in tables], dtype=np.float64)) for k in tables[0]}
        entry["events"] = [planning_events(r.protocol, r.per_sample) for r in results]  # one per seed
        if resamples > 0 and results[0].num_samples > 0:
            per_seed = [figure_values(r.protocol, r.per_sample) for r in results]
            mean_values = {k: np.mean([v[k] for v in per_seed], axis=0) for k in per_seed[0]}
            entry["interval_of_mean"] = protocol_intervals(results[0].protocol, results[0].per_sample, resamples,
                                                           boot_seed, values=mean_values)
        out["protocols"][name] = entry
    return out


def apply_seed_means(doc: Dict[str, Any], block: Mapping[str, Any]) -> None:
    """Make metrics.json's planning tables the means over seeds and their intervals those of the mean, so that
    ``ddeval compare`` shows the run's mean (``--ci``: with the interval of the mean)."""
    for name, entry in block["protocols"].items():
        plan = doc["planning"][name]
        plan["table"] = {k: v["mean"] for k, v in entry.items() if k not in _NOT_FIGURES}
        plan["table_is_mean_over_seeds"] = len(block["seeds"])
        plan.pop("events", None)  # the first file's; the counts of every seed are events_per_seed
        plan["events_per_seed"] = entry["events"]
        plan.pop("intervals", None)
        if "interval_of_mean" in entry:
            plan["intervals"] = entry["interval_of_mean"]


def _event_range(counts: Sequence[Mapping[str, Any]], column: int) -> str:
    """"2-4 of 69" (samples with a hit at that step, min-max over the seeds); "" for L2 and avg."""
    if not counts or column >= len(counts[0]["at_t"]):
        return ""
    hits = [ev["at_t"][column] for ev in counts]
    span = f"{min(hits):,}" if min(hits) == max(hits) else f"{min(hits):,}-{max(hits):,}"
    return f"{span} of {counts[0]['samples']:,}"


def format_seeds(block: Mapping[str, Any], col_keys: Mapping[str, str]) -> str:
    """Markdown: per protocol, L2 and reported collision at 1 / 2 / 3 s / avg: mean, std over seeds, [min, max],
    95 % interval of the mean."""
    scenes = [e["interval_of_mean"]["scenes"] for e in block["protocols"].values() if "interval_of_mean" in e]
    lines = [f"test seeds {block['seeds']} ({len(block['seeds'])} files of one run): mean ± std over seeds "
             "[min, max]; 95 % scene-bootstrap interval of the mean"
             + (f" ({min(scenes)} scene(s){few_scenes_note(min(scenes))})" if scenes else ""),
             "| protocol | figure | t | mean ± std | [min, max] | interval of the mean | events over seeds |",
             "|---" * 7 + "|"]
    for name, entry in block["protocols"].items():
        for key, scale, label in (("L2", 1.0, "L2 (m)"), (col_keys[name], 100.0, f"Col. (%) [{col_keys[name]}]")):
            if key not in entry:
                continue
            e, iv = entry[key], (entry.get("interval_of_mean") or {}).get("groups", {}).get("all", {}).get(key)
            counts = [ev[key] for ev in entry.get("events", []) if key in ev]
            for c, t in enumerate(COLUMNS):
                ci = f"[{scale * iv['lo'][c]:.3f}, {scale * iv['hi'][c]:.3f}]" if iv else "–"
                lines.append(f"| {name} | {label} | {t} | {scale * e['mean'][c]:.3f} ± {scale * e['std'][c]:.3f} | "
                             f"[{scale * e['min'][c]:.3f}, {scale * e['max'][c]:.3f}] | {ci} | "
                             f"{_event_range(counts, c)} |")
    return "\n".join(lines)
