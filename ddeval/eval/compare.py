"""Comparison tables: several runs and published rows in one table, one column group per protocol.

Every column group is a (quantity, protocol) pair -- ``L2 [sparsedrive]``, ``Col [stp3]``... -- so numbers of
different protocols can never share a column. A run's protocol is identified by its card
(``PlanningResult.to_dict()["protocol"]``); a card whose content differs from ddeval's registry card of the same name
(or from another run's card of that name) is a different protocol under a reused name, and :func:`compare` refuses
it. Published rows carry protocol names (``ddeval.eval.published``); L2 and collision may come from different
protocols in one row (SparseDrive's pre-release collision code).

Units: L2 in m; collision rates in % (ddeval results carry fractions and are multiplied by 100 here).

Tables never mix datasets silently: every row carries its data (:class:`~ddeval.eval.data_ref.DataRef`: dataset --
real nuScenes or ddeval's synthetic one with its seed --, version, split, samples; runs from metrics.json's ``data``
block, published rows nuScenes v1.0-trainval val, 6019 samples), shown as a ``data`` marker per row and named in one
line above the table. Marks are given only among rows on the same data; a row of unknown data (a metrics.json
without the block) is ranked with no other row.

Markdown and LaTeX mark the best value of each column in bold and the second underlined (lower is better for L2 and
collision, higher for FPS; values are ranked as displayed, so equal shown values tie). An FPS column appears when a
run's predictions meta (``meta.fps``) or a published row has one. With ``protocol=NAME`` the main table holds the runs
of that protocol and the published rows whose L2 and collision protocols are both NAME; the other published rows
follow in a separate table under their own protocol columns.
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import math
from dataclasses import dataclass, field, replace
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

from ddeval.argtypes import non_negative_int
from ddeval.errors import InputError
from ddeval.eval.data_ref import DataRef
from ddeval.eval.intervals_table import CI_NOTE, CI_STYLES, ci_suffix
from ddeval.eval.published import PUBLISHED_ONLY_PROTOCOLS, PUBLISHED_PLANNING, PublishedRow, known_protocol
from ddeval.eval.timing import load_timing, timing_entries, timing_note
from ddeval.metrics.planning_results import COLUMNS
from ddeval.metrics.protocols import PROTOCOLS

__all__ = ["compare", "table_rows", "FORMATS"]

FORMATS = ("markdown", "latex", "csv")
QUANTITIES = ("L2", "Col")
UNITS = {"L2": "m", "Col": "%"}


@dataclass
class _Row:
    name: str
    kind: str  # "published" or "run"
    source: str
    values: Dict[Tuple[str, str], Tuple[float, ...]]  # (quantity, protocol) -> 4 values
    note: str = ""
    fps: Optional[float] = None
    data: DataRef = DataRef()
    min_l2: Dict[str, float] = field(default_factory=dict)  # protocol -> min-over-K L2 avg (m)
    diversity: Optional[float] = None  # mode diversity D, fraction
    k: Optional[str] = None  # candidates per sample ("18", or "3-4" when it varies)
    time_ms: Optional[float] = None  # planning-module time per sample (benchmark file)
    params: Optional[float] = None  # planning-module parameters
    ci: Dict[Tuple[str, str], Tuple[Tuple[float, ...], Tuple[float, ...]]] = field(default_factory=dict)  # (lo, hi)


@dataclass(frozen=True)
class _Extra:
    """One column after the protocol groups: headers, the row's value, how it is ranked and shown."""

    md: str
    tex: str
    csv: str
    value: Any  # _Row -> Optional[float | str]
    higher: Optional[bool]  # None: not ranked
    digits: int
    note: str = ""  # what the column is, listed under the table


#: What the multi-mode columns are (listed under a table that shows them).
MIN_L2_NOTE = ("minL2 avg: min-over-K L2, avg of 1 / 2 / 3 s: per sample the candidate with the lowest ADE, scored "
               "by the protocol's own L2 (ddeval score's multimode block)")
D_NOTE = ("D: mode diversity of all K candidates, DiffusionDrive Eq. 1 (1 - mean IoU of each mode with the union; "
          "modes buffered by half the ego width), mean over samples, higher = more diverse")
K_NOTE = "K: candidates per sample"


def _card_json(card: Mapping[str, Any]) -> str:
    """Canonical text of a card (NaN-safe equality)."""
    return json.dumps(dict(card), sort_keys=True, default=str)


def _result_items(results: Sequence[Any]) -> List[Tuple[str, Mapping[str, Any]]]:
    """Normalise runs to (name, metrics dict) pairs."""
    out = []
    for i, item in enumerate(results):
        name: Optional[str] = None
        if isinstance(item, tuple) and len(item) == 2:
            name, item = item
        if hasattr(item, "to_dict"):
            item = item.to_dict()
        if not isinstance(item, Mapping) or "protocol" not in item or "table" not in item:
            raise InputError(f"compare: results[{i}]", "a metrics dict with 'protocol' (card) and 'table' "
                             "(PlanningResult.to_dict()), optionally with 'name'", type(item).__name__)
        out.append((str(name or item.get("name") or f"run {i + 1}"), item))
    return out


def _older_spelling_of_same_card(mine: Mapping[str, Any], ref: Mapping[str, Any], diff: Sequence[str]) -> bool:
    """One card of the two (either) was written before fields were added to the card class: same name and
    version, and the differences are only fields it lacks. Same numbers by the versioning rule: one column."""
    return mine.get("version") == ref.get("version") and any(all(k not in card for k in diff) for card in (mine, ref))


def _check_card(name: str, card: Mapping[str, Any], seen: Dict[str, str]) -> str:
    """The protocol key of a run's card; refuses a reused name with different content."""
    proto = card.get("name")
    if not isinstance(proto, str):
        raise InputError(f"compare: {name}.protocol.name", "a protocol name", repr(proto))
    text = _card_json(card)
    reference = _card_json(PROTOCOLS[proto].to_dict()) if proto in PROTOCOLS else seen.get(proto)
    if reference is not None and reference != text:
        mine, ref = json.loads(text), json.loads(reference)
        diff = sorted(k for k in set(mine) | set(ref) if json.dumps(mine.get(k)) != json.dumps(ref.get(k)))
        if _older_spelling_of_same_card(mine, ref, diff):
            return proto
        raise InputError(f"compare: {name}.protocol {proto!r}",
                         "the same card as every other number in that column",
                         f"a card differing in {diff}",
                         "numbers of different protocols cannot share a column; give the modified card its own name")
    seen.setdefault(proto, text)
    return proto


def table_rows(results: Sequence[Any] = (), published: Union[None, str, Sequence[Any]] = None) -> List[_Row]:
    """The rows of a comparison: published rows first (in the given order), then one row per run name and data."""
    rows: List[_Row] = []
    if published == "all":
        published = PUBLISHED_PLANNING
    for r in published or ():
        if not isinstance(r, PublishedRow):
            raise InputError("compare: published", "PublishedRow objects or 'all'", type(r).__name__)
        for proto in (r.l2_protocol, r.col_protocol):
            if not known_protocol(proto):
                raise InputError(f"compare: published row {r.method!r}", "a known protocol name", repr(proto))
        rows.append(_Row(r.method, "published", r.source, {("L2", r.l2_protocol): r.l2, ("Col", r.col_protocol): r.col},
                         "" if r.verified else "protocol reported, not verified", r.fps, r.data))
    seen: Dict[str, str] = {}
    runs: Dict[Tuple[str, DataRef], _Row] = {}
    for name, res in _result_items(results):
        if res.get("table_is_mean_over_seeds"):  # `ddeval score` of several test seeds: say what the row is
            name = f"{name} (mean of {res['table_is_mean_over_seeds']} seeds)"
        card = res["protocol"]
        proto = _check_card(name, card, seen)
        table = res["table"]
        col_key = card.get("reported_col_key", "obj_box_col")
        data = DataRef.from_block(res.get("data"))
        row = runs.setdefault((name, data), _Row(name, "run", "this run", {}, data=data))
        if res.get("fps") is not None:
            row.fps = float(res["fps"])
        _take_multimode(row, proto, res.get("multimode"))
        for qty, key, scale in (("L2", "L2", 1.0), ("Col", col_key, 100.0)):
            if key not in table:
                continue
            if (qty, proto) in row.values:
                raise InputError(f"compare: run {name!r}", f"one result per protocol, {proto!r} given twice", "2")
            vals = tuple(float(v) * scale for v in table[key])
            if len(vals) != 4:
                raise InputError(f"compare: {name}.table.{key}", "[1 s, 2 s, 3 s, avg]", f"{len(vals)} values")
            row.values[(qty, proto)] = vals
            _take_interval(row, qty, proto, key, scale, res.get("intervals"))
    return rows + list(runs.values())


def _take_interval(row: _Row, qty: str, proto: str, key: str, scale: float,
                   block: Optional[Mapping[str, Any]]) -> None:
    """The run's 95 % interval of one figure (metrics.json ``planning[p].intervals``, group "all"), if scored."""
    fig = ((block or {}).get("groups", {}).get("all") or {}).get(key)
    if fig:
        row.ci[(qty, proto)] = (tuple(scale * float(v) for v in fig["lo"]), tuple(scale * float(v) for v in fig["hi"]))


def _take_multimode(row: _Row, proto: str, block: Optional[Mapping[str, Any]]) -> None:
    """A run's min-over-K L2 avg under ``proto``, D and K from its metrics.json ``multimode`` block (if any)."""
    if not block:
        return
    entry = (block.get("min_over_k_l2") or {}).get("protocols", {}).get(proto)
    if entry is not None:
        row.min_l2[proto] = float(entry["table"][3])
    if block.get("diversity") is not None:
        row.diversity = float(block["diversity"]["D"])
    ks = block.get("K_values") or []
    row.k = str(ks[0]) if len(ks) == 1 else (f"{ks[0]}-{ks[-1]}" if ks else None)


def _extras(rows: Sequence[_Row], groups: Sequence[Tuple[str, str]], digits: int, time_note: str = ""
            ) -> List[_Extra]:
    """The columns after the protocol groups that some row has: min-over-K L2 avg per protocol (in group order),
    D, K, planning-module time and parameters (``time_note`` says how they were measured), FPS."""
    protos = [p for p in dict.fromkeys(p for _, p in groups) if any(p in r.min_l2 for r in rows)]
    protos += sorted({p for r in rows for p in r.min_l2} - set(protos))
    out = [_Extra(f"minL2 avg (m) [{p}]", rf"min$_K$ L2 avg (m), \texttt{{{_latex_escape(p)}}}", f"minL2_avg[{p}]",
                  lambda r, p=p: r.min_l2.get(p), False, digits, MIN_L2_NOTE) for p in protos]
    if any(r.diversity is not None for r in rows):
        out.append(_Extra("D (%)", r"$\mathcal{D}$ (\%)", "D_pct",
                          lambda r: None if r.diversity is None else 100 * r.diversity, True, 1, D_NOTE))
    if any(r.k is not None for r in rows):
        out.append(_Extra("K", "K", "K", lambda r: r.k, None, 0, K_NOTE))
    if any(r.time_ms is not None for r in rows):
        out.append(_Extra("plan time (ms)", "Plan time (ms)", "plan_time_ms", lambda r: r.time_ms, False, 3,
                          time_note))
    if any(r.params is not None for r in rows):
        out.append(_Extra("plan params (M)", "Plan para. (M)", "plan_params_M",
                          lambda r: None if r.params is None else r.params / 1e6, False, 3, time_note))
    if any(r.fps is not None for r in rows):
        out.append(_Extra("FPS", "FPS", "fps", lambda r: r.fps, True, 1))
    return out


def _groups(rows: Sequence[_Row]) -> List[Tuple[str, str]]:
    """Column groups present, ordered by protocol (registry order, published-only, custom) then L2 before Col."""
    present = {k for r in rows for k in r.values}
    order = list(PROTOCOLS) + list(PUBLISHED_ONLY_PROTOCOLS)
    protos = sorted({p for _, p in present}, key=lambda p: (order.index(p) if p in order else len(order), p))
    return [(q, p) for p in protos for q in QUANTITIES if (q, p) in present]


def _fmt(v: Any, digits: int) -> str:
    if isinstance(v, str):
        return v
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def _protocol_notes(groups: Sequence[Tuple[str, str]]) -> List[str]:
    notes = []
    for p in dict.fromkeys(p for _, p in groups):
        if p in PROTOCOLS:
            card = PROTOCOLS[p]
            notes.append(f"{p} v{card.version}: {card.reference}")
        elif p in PUBLISHED_ONLY_PROTOCOLS:
            notes.append(f"{p}: {PUBLISHED_ONLY_PROTOCOLS[p]}")
        else:
            notes.append(f"{p}: custom card (see the run's metrics file)")
    return notes


def _latex_escape(text: str) -> str:
    text = text.replace("\\", "\x00")
    for a, b in (("&", r"\&"), ("%", r"\%"), ("_", r"\_"), ("#", r"\#"), ("$", r"\$"), ("{", r"\{"), ("}", r"\}")):
        text = text.replace(a, b)
    return text.replace("\x00", r"\textbackslash{}")


def _ranks(columns: Sequence[Sequence[Optional[float]]], higher_better: Sequence[bool], digits: int
           ) -> List[List[Optional[str]]]:
    """Per column, "best" / "second" / None for each row (ranked by the value as displayed; ties share a rank).

    Args:
        columns: C columns of R values (None = no value); higher_better: (C,) direction per column.

    Returns:
        R lists of C marks; a column with fewer than two distinct shown values gets no marks.
    """
    n_rows = len(columns[0]) if columns else 0
    marks: List[List[Optional[str]]] = [[None] * len(columns) for _ in range(n_rows)]
    for j, (col, high) in enumerate(zip(columns, higher_better)):
        shown = [None if v is None or math.isnan(v) else round(v, digits) for v in col]
        distinct = sorted({v for v in shown if v is not None}, reverse=high)
        if len(distinct) < 2:
            continue
        for i, v in enumerate(shown):
            if v == distinct[0]:
                marks[i][j] = "best"
            elif v == distinct[1]:
                marks[i][j] = "second"
    return marks


_MARK = {"markdown": {"best": "**{}**", "second": "<u>{}</u>"},
         "latex": {"best": r"\textbf{{{}}}", "second": r"\underline{{{}}}"}}


def _rank_groups(rows: Sequence[_Row]) -> List[List[int]]:
    """Row indices of each set of rows ranked together: the rows on the same known data; every row of unknown data
    alone."""
    groups: Dict[Any, List[int]] = {}
    for i, r in enumerate(rows):
        groups.setdefault(r.data if r.data.known else ("unknown", i), []).append(i)
    return list(groups.values())


def data_markers(rows: Sequence[_Row]) -> Tuple[List[str], List[Tuple[str, str, int]]]:
    """(marker of each row, legend [(marker, data label, number of rows)]): A, B, ... per data in order of first
    appearance; every row of unknown data gets ``?``."""
    letters: Dict[Any, str] = {}
    marks = []
    for r in rows:
        key = r.data if r.data.known else "?"
        if key not in letters:
            letters[key] = "?" if key == "?" else chr(ord("A") + sum(k != "?" for k in letters))
        marks.append(letters[key])
    labels = {letters[r.data if r.data.known else "?"]: r.data.label() for r in rows}
    return marks, [(m, labels[m], marks.count(m)) for m in dict.fromkeys(marks)]


def data_line(rows: Sequence[_Row]) -> str:
    """The line above a table: its data, or, when its rows are on different data, every data group."""
    _, legend = data_markers(rows)
    parts = [f"[{m}] {label} ({n} row{'s' * (n != 1)}{', not ranked' if m == '?' else ''})"
             for m, label, n in legend]
    if len(legend) == 1 and legend[0][0] != "?":
        return f"Data: [{legend[0][0]}] {legend[0][1]} (all rows)."
    return ("Rows on different data; best / second are marked only among rows on the same data: "
            + "; ".join(parts) + ".")


def _cells(rows: Sequence[_Row], groups: Sequence[Tuple[str, str]], digits: int, fmt: str,
           extras: Sequence[_Extra], ci: Optional[str] = None) -> List[List[str]]:
    """Formatted cells (group values, then the extra columns), with best / second marks for Markdown and LaTeX
    (each ranked column ranked within each set of rows on the same data) and, with ``ci`` ("pm" / "interval"),
    each run value's 95 % interval after it (:func:`ddeval.eval.intervals_table.ci_suffix`)."""
    cells = _ranked_cells(rows, groups, digits, fmt, extras)
    if ci:
        for r, row_cells in zip(rows, cells):
            for g, (qty_proto) in enumerate(groups):
                lo_hi = r.ci.get(qty_proto)
                for c in range(4):
                    if lo_hi and row_cells[4 * g + c]:
                        row_cells[4 * g + c] += ci_suffix(lo_hi[0][c], lo_hi[1][c], digits, ci, fmt)
    return cells


def _ranked_cells(rows: Sequence[_Row], groups: Sequence[Tuple[str, str]], digits: int, fmt: str,
                  extras: Sequence[_Extra]) -> List[List[str]]:
    """The cells of :func:`_cells` without intervals."""
    values = [[v for g in groups for v in (r.values.get(g) or (None,) * 4)] + [e.value(r) for e in extras]
              for r in rows]
    higher = [False] * (4 * len(groups)) + [e.higher for e in extras]
    digit_per_col = [digits] * (4 * len(groups)) + [e.digits for e in extras]
    cells = [[_fmt(v, digit_per_col[j]) for j, v in enumerate(vals)] for vals in values]
    if fmt in _MARK and rows:
        for members in _rank_groups(rows):
            for j in range(len(higher)):
                if higher[j] is None:
                    continue
                marks = _ranks([[values[i][j] for i in members]], [higher[j]], digit_per_col[j])
                for i, mark in zip(members, marks):
                    if mark[0]:
                        cells[i][j] = _MARK[fmt][mark[0]].format(cells[i][j])
    return cells


def _split_published(rows: Sequence[_Row], protocol: str) -> Tuple[List[_Row], List[_Row]]:
    """(rows of ``protocol``: runs restricted to it + published rows entirely under it, the other published rows)."""
    main, other = [], []
    for r in rows:
        if r.kind == "published" and any(p != protocol for _, p in r.values):
            other.append(r)
        else:
            kept = {k: v for k, v in r.values.items() if k[1] == protocol}
            if kept or r.kind == "published":
                main.append(replace(r, values=kept, min_l2={p: v for p, v in r.min_l2.items() if p == protocol}))
    return main, other


def _render(rows: Sequence[_Row], fmt: str, digits: int, time_note: str = "", ci: Optional[str] = None) -> str:
    """One Markdown / LaTeX table: its data line, then method, data marker, column groups per protocol, the extra
    columns some row has (min-over-K L2, D, K, plan time / parameters, FPS); then the protocol notes, what the
    extra columns are, and the sources."""
    groups = _groups(rows)
    extras = _extras(rows, groups, digits, time_note)
    cells = _cells(rows, groups, digits, fmt, extras, ci)
    sources = list(dict.fromkeys(r.source for r in rows if r.kind == "published"))
    labels = [r.name + (f" [{sources.index(r.source) + 1}]" if r.kind == "published" else "")
              + (" (unverified protocol)" if r.note else "") for r in rows]
    markers, _ = data_markers(rows)
    notes = _protocol_notes(groups)
    shown = list(dict.fromkeys(e.note for e in extras if e.note)) + ([CI_NOTE[ci]] if ci else [])
    if fmt == "markdown":
        head = ["method", "data"] + [f"{q} {s} ({UNITS[q]}) [{p}]" for q, p in groups for s in COLUMNS] + [
            e.md for e in extras]
        lines = [data_line(rows), "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        lines += ["| " + " | ".join([lab, m] + [c or "–" for c in cs]) + " |"
                  for lab, m, cs in zip(labels, markers, cells)]
        lines += ["", "Column groups are protocols:"] + [f"- {n}" for n in notes]
        lines += ["", "Other columns:"] + [f"- {n}" for n in shown] if shown else []
        lines += ["", "Sources:"] + [f"[{i + 1}] {s}" for i, s in enumerate(sources)] if sources else []
        return "\n".join(lines) + "\n"
    spec = "lc" + "".join("|cccc" for _ in groups) + "|c" * len(extras)
    top = " & ".join(["", ""] + [rf"\multicolumn{{4}}{{c}}{{{q} ({_latex_escape(UNITS[q])}), "
                                 rf"\texttt{{{_latex_escape(p)}}}}}" for q, p in groups]
                     + [e.tex for e in extras])
    sub = " & ".join(["Method", "Data"] + list(COLUMNS) * len(groups) + [""] * len(extras))
    body = [" & ".join([_latex_escape(lab), m] + [c or "--" for c in cs]) + r" \\"
            for lab, m, cs in zip(labels, markers, cells)]
    lines = ["% " + data_line(rows), rf"\begin{{tabular}}{{{spec}}}", r"\hline", top + r" \\",
             sub + r" \\", r"\hline", *body, r"\hline", r"\end{tabular}", "", "% Column groups are protocols:"]
    lines += [f"% {n}" for n in notes] + [f"% {n}" for n in shown] + [f"% [{i + 1}] {s}" for i, s in
                                                                        enumerate(sources)]
    return "\n".join(lines) + "\n"


def compare(results: Sequence[Any] = (), published: Union[None, str, Sequence[Any]] = None, fmt: str = "markdown",
            digits: int = 2, protocol: Optional[str] = None, timing: Optional[Mapping[str, Any]] = None,
            ci: Optional[str] = None) -> str:
    """A comparison table of runs and published rows.

    Args:
        results: metrics dicts with their protocol card (``PlanningResult.to_dict()``, optionally with ``"name"``),
            ``(name, dict)`` pairs, or ``(name, PlanningResult)`` pairs. One run may appear under several protocols.
            A dict's ``"data"`` (metrics.json's ``data`` block) says what it was computed on; without it the run is
            on unknown data and ranked with no other row.
        published: ``"all"``, a sequence of :class:`~ddeval.eval.published.PublishedRow` (see ``published_rows``),
            or None.
        fmt: ``"markdown"``, ``"latex"`` or ``"csv"``.
        digits: decimals shown.
        protocol: restrict the main table to this protocol (the runs' columns of it and the published rows wholly
            under it); published rows of other protocols are listed separately (Markdown / LaTeX: a second table
            under their own protocol columns; CSV: ``kind`` = ``published (other protocol)``).
        timing: a planning-module timing document (``tools/benchmarks/planning_module_time.py``, read by
            :func:`ddeval.eval.timing.load_timing`): its per-model median time and parameters become the
            ``plan time (ms)`` / ``plan params (M)`` columns of the runs of the same name.
        ci: None (tables as before), "pm" (``0.57 ± 0.03``: half the 95 % interval's width) or "interval"
            (``0.57 [0.54, 0.60]``) after each run value that metrics.json gives an interval for (``ddeval score
            --bootstrap``); CSV gets ``_lo`` / ``_hi`` columns instead. Published rows have none (said in the note).

    A run whose dict has ``"multimode"`` (metrics.json's block) gets ``minL2 avg`` (per protocol), ``D (%)`` and
    ``K`` columns; without any such run or timing the table is what it was before those columns existed.

    Returns:
        The table as text; Markdown and LaTeX start with the data line (the data of the rows, or every data group
        when they differ) and end with the protocol of every column group and the row sources.

    Raises:
        InputError: an unknown format, a malformed result, a card that reuses a protocol name with different
            settings (its numbers would share a column with another protocol's), or a timing document naming
            none of the runs.
    """
    if fmt not in FORMATS:
        raise InputError("compare: fmt", f"one of {FORMATS}", repr(fmt))
    if ci is not None and ci not in CI_STYLES:
        raise InputError("compare: ci", f"None or one of {CI_STYLES}", repr(ci))
    rows = table_rows(results, published)
    note = _apply_timing(rows, timing) if timing is not None else ""
    other: List[_Row] = []
    if protocol is not None:
        if not known_protocol(protocol):
            raise InputError("compare: protocol", "a known protocol name", repr(protocol))
        rows, other = _split_published(rows, protocol)
    if fmt == "csv":
        every = rows + [replace(r, kind="published (other protocol)") for r in other]
        groups = _groups(every)
        extras = _extras(every, groups, digits)
        cells = _cells(every, groups, digits, fmt, extras)
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["method", "kind", "source", "data"] + [f"{q}_{s}[{p}]" for q, p in groups for s in COLUMNS]
                   + [e.csv for e in extras] + (_ci_header(groups) if ci else []))
        for r, c in zip(every, cells):
            w.writerow([r.name, r.kind, r.source, r.data.label()] + c + (_ci_csv(r, groups, digits) if ci else []))
        return buf.getvalue()
    text = _render(rows, fmt, digits, note, ci)
    if other:
        title = f"Published rows under other protocols than {protocol!r} (their own columns):"
        text += ("\n" + title + "\n\n" if fmt == "markdown" else "\n% " + title + "\n") + _render(other, fmt, digits)
    return text


def _ci_header(groups: Sequence[Tuple[str, str]]) -> List[str]:
    """CSV ``--ci`` columns: the 95 % interval's ends of every group column."""
    return [f"{q}_{s}[{p}]_{end}" for q, p in groups for s in COLUMNS for end in ("lo", "hi")]


def _ci_csv(row: _Row, groups: Sequence[Tuple[str, str]], digits: int) -> List[str]:
    out = []
    for g in groups:
        lo_hi = row.ci.get(g)
        for c in range(4):
            out += [_fmt(lo_hi[0][c], digits), _fmt(lo_hi[1][c], digits)] if lo_hi else ["", ""]
    return out


def _apply_timing(rows: Sequence[_Row], timing: Mapping[str, Any]) -> str:
    """Set each run row's plan time / parameters from the timing document's model of the same name; returns the
    note saying how they were measured. A document naming none of the runs is refused (wrong file or names)."""
    entries = timing_entries(timing)
    runs = [r for r in rows if r.kind == "run"]
    matched = [r for r in runs if r.name in entries]
    if runs and not matched:
        names = ", ".join(sorted({r.name for r in runs}))
        raise InputError("compare: --timing", f"models named like the runs ({names})",
                         f"models {', '.join(sorted(entries))}",
                         "name each benchmark model NAME=CONFIG[:CHECKPOINT] with the run's metrics.json 'model'")
    for r in matched:
        r.time_ms, r.params = entries[r.name]
    return timing_note(timing)


def load_metrics_runs(paths: Sequence[str], protocol: Optional[str] = None) -> List[Tuple[str, Mapping[str, Any]]]:
    """(run name, planning result dict) pairs from `ddeval score` metrics.json files, optionally one protocol; each
    result carries the file's ``data`` block (None in files written before it existed), ``meta.fps`` and the
    ``multimode`` block when the predictions had candidates."""
    runs: List[Tuple[str, Mapping[str, Any]]] = []
    for path in paths:
        try:
            with open(path) as f:
                doc = json.load(f)
        except (OSError, ValueError) as exc:
            raise InputError(path, "a metrics.json written by `ddeval score`", f"{type(exc).__name__}: {exc}") from None
        if not isinstance(doc, dict) or doc.get("schema") != "ddeval.metrics":
            raise InputError(path, "schema 'ddeval.metrics' (a `ddeval score` output)",
                             repr(doc.get("schema") if isinstance(doc, dict) else type(doc).__name__))
        meta = doc.get("meta")
        fps = meta.get("fps") if isinstance(meta, dict) else None
        extra = {"data": doc.get("data"), **({"fps": fps} if fps is not None else {}),
                 **({"multimode": doc["multimode"]} if doc.get("multimode") else {})}
        planning = doc.get("planning", {})
        bad = [k for k, v in planning.items() if not isinstance(v, dict)] if isinstance(planning, dict) else ["*"]
        if bad:
            raise InputError(f"{path}: planning", "{protocol: result dict} (a `ddeval score` output)",
                             f"a {type(planning).__name__}" + (f" with non-dict {bad[:3]}" if planning else ""),
                             "re-run `ddeval score --out`")
        for name, result in planning.items():
            if protocol is None or name == protocol:
                runs.append((str(doc.get("model") or path), dict(result, **extra)))
    if protocol is not None and not runs:
        raise InputError("--protocol", f"a protocol scored in {list(paths)}", repr(protocol),
                         "run `ddeval score --protocol all` or choose one of those scored")
    return runs


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `ddeval compare`."""
    p.add_argument("metrics", nargs="*", help="metrics.json files written by `ddeval score`")
    p.add_argument("--published", action="store_true", help="add the published rows (with their protocols)")
    p.add_argument("--protocol", default=None, help="only this protocol's columns from the runs")
    p.add_argument("--format", dest="fmt", default="md", choices=["md", "latex", "csv"], help="table format")
    p.add_argument("--digits", type=non_negative_int, default=2, help="decimals shown")
    p.add_argument("--ci", nargs="?", const="pm", default=None, choices=list(CI_STYLES),
                   help="show each run value's 95 %% scene-bootstrap interval: pm (0.57 ± 0.03, the default) or "
                        "interval (0.57 [0.54, 0.60]); CSV gets _lo / _hi columns")
    p.add_argument("--paired", action="store_true",
                   help="A B: per-sample differences of two runs on the same samples with their paired scene-bootstrap "
                        "95 %% interval (reads the per-sample CSVs next to each metrics.json)")
    p.add_argument("--bootstrap", type=non_negative_int, default=1000, metavar="N", help="--paired: resamples")
    p.add_argument("--bootstrap-seed", type=non_negative_int, default=0, help="--paired: seed of the resamples")
    p.add_argument("--timing", default=None, metavar="FILE",
                   help="planning-module time / parameters JSON of tools/benchmarks/planning_module_time.py, merged "
                        "by run name")


def run(args: argparse.Namespace) -> int:
    if not args.metrics and not args.published:
        raise InputError("ddeval compare", "metrics.json files and/or --published", "neither")
    fmt = {"md": "markdown"}.get(args.fmt, args.fmt)
    if args.paired:
        from ddeval.eval.paired import format_paired, paired_compare, refuse_paired_options

        refuse_paired_options(args.metrics, args.published)
        doc = paired_compare(args.metrics[0], args.metrics[1], args.protocol, args.bootstrap, args.bootstrap_seed)
        print(format_paired(doc, fmt, max(args.digits, 3)), end="")
        return 0
    runs = load_metrics_runs(args.metrics, args.protocol)
    timing = load_timing(args.timing) if args.timing else None
    print(compare(runs, "all" if args.published else None, fmt, args.digits, args.protocol, timing, args.ci),
          end="")
    return 0
