"""Text of the bootstrap intervals: `ddeval score`'s interval table and the cells of `ddeval compare --ci`."""
from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np

from ddeval.eval.bootstrap import few_scenes_note
from ddeval.metrics.planning_results import PlanningResult

#: `ddeval compare --ci` styles and the table note each adds.
CI_STYLES = ("pm", "interval")
_CI_METHOD = "95 % scene-level bootstrap of each run (metrics.json `bootstrap`; ddeval score --bootstrap)"
CI_NOTE = {"pm": f"value ± half the width of its {_CI_METHOD}; published rows have no intervals (their papers "
                 "report none)",
           "interval": f"value [lo, hi]: its {_CI_METHOD}; published rows have no intervals (their papers report "
                       "none)"}


def ci_suffix(lo: float, hi: float, digits: int, style: str, fmt: str) -> str:
    """What `ddeval compare --ci` puts after a value: " ± 0.03" / " [0.54, 0.60]" (LaTeX: $\\pm$)."""
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return ""
    if style == "pm":
        sign = r"$\pm$" if fmt == "latex" else "±"
        return f" {sign} {(hi - lo) / 2:.{digits}f}"
    return f" [{lo:.{digits}f}, {hi:.{digits}f}]"


def events_text(events: Mapping[str, Any], column: int) -> str:
    """"5 of 6,019" (samples with a hit at that step) for a 1 / 2 / 3 s column, "" for avg."""
    if column >= len(events.get("at_t", [])):
        return ""
    return f"{events['at_t'][column]:,} of {events['samples']:,}"


def interval_cell(value: Optional[float], lo: Optional[float], hi: Optional[float], scale: float = 1.0,
                  style: str = "interval", digits: int = 3) -> str:
    """``0.570 [0.540, 0.600]`` (style "interval") or ``0.570 ± 0.030`` (style "pm": half the interval width)."""
    if value is None or not np.isfinite(value):
        return "n/a"
    v = f"{scale * value:.{digits}f}"
    if lo is None or hi is None or not (np.isfinite(lo) and np.isfinite(hi)):
        return v
    if style == "pm":
        return f"{v} ± {scale * (hi - lo) / 2:.{digits}f}"
    return f"{v} [{scale * lo:.{digits}f}, {scale * hi:.{digits}f}]"


def _native(result: PlanningResult, group: str) -> Dict[str, List[float]]:
    if group == "all":
        return result.table()
    return result.breakdown.get(group, {}).get("table", {})


def _row(group: str, label: str, key: str, native: Mapping[str, Sequence[float]], fig: Mapping[str, Any],
         scale: float) -> str:
    values = list(native.get(key, fig["mean"]))
    cells = []
    for c in range(len(fig["lo"])):
        cell = interval_cell(values[c], fig["lo"][c], fig["hi"][c], scale)
        if "events" in fig and events_text(fig["events"], c):
            cell += f" ({events_text(fig['events'], c)})"
        cells.append(cell)
    return f"| {group} | {label} | " + " | ".join(cells) + " |"


def format_intervals(result: PlanningResult, entry: Mapping[str, Any], method: Mapping[str, Any]) -> str:
    """Markdown: every group's L2 and reported collision figure with its 95 % interval; collisions carry their
    event counts (samples with a hit at 1 / 2 / 3 s of the evaluated ones)."""
    col_key = result.protocol.reported_col_key
    lines = [f"intervals ({result.protocol.name}): value [95 % interval], {method['method']}, "
             f"{method['resamples']} resamples of {entry['scenes']} scene(s), seed {method['seed']}; "
             f"Col. (%) [{col_key}] with the samples that have a hit at that step{few_scenes_note(entry['scenes'])}",
             "| group | figure | 1s | 2s | 3s | avg |", "|---" * 6 + "|"]
    for group, g in entry["groups"].items():
        if not g["samples"]:
            continue
        native = _native(result, group)
        if "L2" in g:
            lines.append(_row(group, "L2 (m)", "L2", native, g["L2"], 1.0))
        if col_key in g:
            lines.append(_row(group, f"Col. (%) [{col_key}]", col_key, native, g[col_key], 100.0))
    return "\n".join(lines)
