"""`ddeval compare A/metrics.json B/metrics.json --paired`: per-sample differences of two runs on the same samples,
their paired scene-bootstrap 95 % interval, and whether each difference is distinguishable from 0.

Both runs are read from their per-sample CSVs (``per_sample_<protocol>.csv`` next to metrics.json, written by
``ddeval score --out``). The runs must be on the same data (metrics.json ``data`` blocks equal) and, per protocol,
evaluate the same samples in the same order (the CSVs' ``token`` and ``evaluated`` columns equal); otherwise the
comparison is refused. The same scene draws resample both runs (:func:`ddeval.eval.bootstrap.paired_intervals`).
"""
from __future__ import annotations

import csv
import io
import os
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import pandas as pd

from ddeval.errors import InputError
from ddeval.eval.bootstrap import (COLUMNS, DEFAULT_RESAMPLES, DEFAULT_SEED, few_scenes_note, method_block,
                                   paired_intervals)
from ddeval.fileio import read_json
from ddeval.metrics.protocols import PROTOCOLS, get_protocol


def _metrics(path: str) -> Dict[str, Any]:
    doc = read_json(path, "metrics", "pass a metrics.json written by `ddeval score --out`", dict)
    if doc.get("schema") != "ddeval.metrics":
        raise InputError(path, "schema 'ddeval.metrics' (a `ddeval score` output)", repr(doc.get("schema")))
    return doc


def _frame(path: str, protocol: str) -> pd.DataFrame:
    """The run's per-sample CSV of ``protocol``, checked for the columns the paired bootstrap reads."""
    csv_path = os.path.join(os.path.dirname(os.path.abspath(path)), f"per_sample_{protocol}.csv")
    try:
        frame = pd.read_csv(csv_path, keep_default_na=False, na_values=[""])
    except (OSError, ValueError) as exc:
        raise InputError(csv_path, f"the per-sample CSV of {protocol} that `ddeval score --out` writes",
                         f"{type(exc).__name__}: {exc}", "re-run `ddeval score ... --out DIR`") from None
    missing = [c for c in ("token", "scene_token", "evaluated", "L2_1") if c not in frame.columns]
    if missing:
        raise InputError(csv_path, "columns token, scene_token, evaluated, L2_1 ...", f"missing {missing}",
                         "re-score with this ddeval (older CSVs have no scene_token)")
    frame["evaluated"] = frame["evaluated"].astype(str).str.lower().isin(("true", "1"))
    return frame


def check_same_samples(a: pd.DataFrame, b: pd.DataFrame, where: str) -> None:
    """Refuse two per-sample frames that do not evaluate the same samples in the same order."""
    ta, tb = a.loc[a["evaluated"], "token"].tolist(), b.loc[b["evaluated"], "token"].tolist()
    if ta != tb:
        only = sorted(set(ta) ^ set(tb))
        found = (f"{len(ta)} and {len(tb)} evaluated samples" + (f", e.g. {only[0]} in one only" if only else
                                                                 ", in another order"))
        raise InputError(where, "the same evaluated samples in both runs (a paired comparison compares sample by "
                         "sample)", found, "score both prediction files on the same GT cache and split, without "
                         "--allow-missing gaps")


def run_labels(da: Mapping[str, Any], db: Mapping[str, Any], path_a: str, path_b: str) -> Tuple[str, str]:
    """The two runs' names for the table: the model names, with the checkpoint files when the names are equal (two
    checkpoints of one run), else the metrics paths."""
    a, b = str(da.get("model") or path_a), str(db.get("model") or path_b)
    if a != b:
        return a, b
    ca, cb = (os.path.basename(str((d.get("meta") or {}).get("checkpoint") or "")) for d in (da, db))
    if ca and cb and ca != cb:
        return f"{a} ({ca})", f"{b} ({cb})"
    return f"{a} ({path_a})", f"{b} ({path_b})"


def _signed(value: float, digits: int) -> str:
    """"+0.072"; a difference that rounds to zero is "+0.000", never "-0.000"."""
    return f"{round(value, digits) + 0.0:+.{digits}f}"


def paired_compare(path_a: str, path_b: str, protocol: Optional[str] = None, resamples: int = DEFAULT_RESAMPLES,
                   seed: int = DEFAULT_SEED) -> Dict[str, Any]:
    """{"a", "b", "bootstrap", "protocols": {name: paired_intervals(...)}} for the protocols both runs scored."""
    if resamples <= 0:
        raise InputError("--bootstrap", "N >= 1 resamples for --paired", str(resamples))
    da, db = _metrics(path_a), _metrics(path_b)
    if (da.get("data") or None) != (db.get("data") or None) or not da.get("data"):
        raise InputError(f"compare --paired {path_a} {path_b}", "two runs on the same data (metrics.json 'data')",
                         f"{da.get('data')} vs {db.get('data')}", "score both on the same GT cache and split")
    names = [p for p in da.get("planning", {}) if p in db.get("planning", {}) and (protocol in (None, p))]
    if not names:
        raise InputError("compare --paired", "a protocol scored in both runs" + (f" ({protocol})" if protocol
                         else ""), f"{sorted(da.get('planning', {}))} vs {sorted(db.get('planning', {}))}")
    label_a, label_b = run_labels(da, db, path_a, path_b)
    out: Dict[str, Any] = {"a": label_a, "b": label_b,
                           "bootstrap": method_block(resamples, seed), "protocols": {}}
    for name in names:
        if name not in PROTOCOLS:
            raise InputError(f"compare --paired: protocol {name!r}", f"one of {list(PROTOCOLS)}", repr(name))
        fa, fb = _frame(path_a, name), _frame(path_b, name)
        check_same_samples(fa, fb, f"compare --paired [{name}]")
        out["protocols"][name] = paired_intervals(get_protocol(name), fa, fb, resamples, seed)
    return out


def _rows(doc: Mapping[str, Any], digits: int) -> List[List[str]]:
    rows = []
    for name, entry in doc["protocols"].items():
        col_key = PROTOCOLS[name].reported_col_key
        for key, label, scale in (("L2", "L2 (m)", 1.0), (col_key, f"Col. (%) [{col_key}]", 100.0)):
            fig = entry["figures"].get(key)
            if fig is None:
                continue
            for c, step in enumerate(COLUMNS):
                rows.append([name, label, step, f"{scale * fig['a'][c]:.{digits}f}",
                             f"{scale * fig['b'][c]:.{digits}f}", _signed(scale * fig["mean"][c], digits),
                             f"[{_signed(scale * fig['lo'][c], digits)}, {_signed(scale * fig['hi'][c], digits)}]",
                             "yes" if fig["distinguishable"][c] else "no"])
    return rows


def format_paired(doc: Mapping[str, Any], fmt: str = "markdown", digits: int = 3) -> str:
    """The paired table: per protocol, figure and column, A, B, A - B, its 95 % interval, distinguishable."""
    head = ["protocol", "figure", "t", "A", "B", "A - B", "95 % interval", "distinguishable from 0"]
    rows = _rows(doc, digits)
    if fmt == "csv":
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(head)
        w.writerows(rows)
        return buf.getvalue()
    b = doc["bootstrap"]
    scenes = sorted({e["scenes"] for e in doc["protocols"].values()})
    samples = sorted({e["samples"] for e in doc["protocols"].values()})
    note = (f"A = {doc['a']}, B = {doc['b']}; paired per-sample differences, {b['method']} ({b['resamples']} "
            f"resamples of {'/'.join(map(str, scenes))} scenes, {'/'.join(map(str, samples))} samples, seed "
            f"{b['seed']}); distinguishable = the 95 % interval excludes 0{few_scenes_note(min(scenes))}")
    if fmt == "latex":
        esc = [[c.replace("%", r"\%").replace("_", r"\_") for c in r] for r in [head] + rows]
        return "\n".join([f"% {note}", r"\begin{tabular}{lllrrrcc}", r"\hline", " & ".join(esc[0]) + r" \\",
                          r"\hline"] + [" & ".join(r) + r" \\" for r in esc[1:]] + [r"\hline", r"\end{tabular}"]) + "\n"
    lines = [note, "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def refuse_paired_options(paths: Sequence[str], published: bool) -> None:
    """--paired takes exactly two metrics.json files and no published rows."""
    if len(paths) != 2 or published:
        raise InputError("ddeval compare --paired", "exactly two metrics.json files (A B) and no --published",
                         f"{len(paths)} files" + (" and --published" if published else ""))
