"""Planning-module timing files (`tools/benchmarks/planning_module_time.py`): their schema, check and reading.

One file holds every model of one benchmark run (same process, machine, threads and batch), so their times are
comparable with one another; ``ddeval compare --timing FILE`` merges them into the table by run name::

    {"schema": "ddeval.planning_module_time", "schema_version": 1,
     "settings": {"device": "cpu", "threads": 1, "batch_size": 1, "warmup": 10, "runs": 100, "statistic": "median"},
     "models": {"NAME": {"time_ms": {"median": 1.9, ...}, "parameters": 123456, "module": "motion_plan_head", ...}}}
"""
from __future__ import annotations

import json
import math
from typing import Any, Dict, Mapping, Tuple

from ddeval.errors import InputError

TIMING_SCHEMA = "ddeval.planning_module_time"
TIMING_VERSION = 1
#: the fewest timed runs per model the table accepts (the issue's "median of at least 50 runs")
MIN_RUNS = 50
_FIX = "write it with `python tools/benchmarks/planning_module_time.py NAME=CONFIG[:CHECKPOINT] ... --out FILE`"


def _positive(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0


def check_timing(doc: Any, where: str = "timing") -> None:
    """Refuse anything but a timing document: schema and version, settings (CPU or not, threads, batch, runs >=
    :data:`MIN_RUNS`), and per model a positive median time in ms and a non-negative integer parameter count."""
    if not isinstance(doc, Mapping) or doc.get("schema") != TIMING_SCHEMA:
        found = repr(doc.get("schema")) if isinstance(doc, Mapping) else type(doc).__name__
        raise InputError(f"{where}: schema", f"{TIMING_SCHEMA!r} (a planning-module timing file)", found, _FIX)
    if doc.get("schema_version") != TIMING_VERSION:
        raise InputError(f"{where}: schema_version", str(TIMING_VERSION), repr(doc.get("schema_version")), _FIX)
    settings = doc.get("settings")
    runs = settings.get("runs") if isinstance(settings, Mapping) else None
    if not isinstance(runs, int) or runs < MIN_RUNS:
        raise InputError(f"{where}: settings.runs", f"an integer >= {MIN_RUNS} (timed runs per model)", repr(runs),
                         "re-run the benchmark with --runs 50 or more")
    models = doc.get("models")
    if not isinstance(models, Mapping) or not models:
        raise InputError(f"{where}: models", "a non-empty {name: entry} object", repr(models), _FIX)
    for name, entry in models.items():
        median = (entry.get("time_ms") or {}).get("median") if isinstance(entry, Mapping) else None
        if not _positive(median):
            raise InputError(f"{where}: models.{name}.time_ms.median", "a positive number of milliseconds",
                             repr(median), _FIX)
        params = entry.get("parameters")
        if not isinstance(params, int) or isinstance(params, bool) or params < 0:
            raise InputError(f"{where}: models.{name}.parameters", "a non-negative integer", repr(params), _FIX)


def load_timing(path: str) -> Dict[str, Any]:
    """The checked timing document at ``path`` (one InputError saying what was expected otherwise)."""
    try:
        with open(path) as f:
            doc = json.load(f)
    except (OSError, ValueError) as exc:
        raise InputError(f"--timing {path}", "a planning-module timing JSON", f"{type(exc).__name__}: {exc}",
                         _FIX) from None
    check_timing(doc, f"--timing {path}")
    return doc


def timing_entries(doc: Mapping[str, Any]) -> Dict[str, Tuple[float, int]]:
    """``{model name: (median ms per sample, parameters)}`` of a (checked here) timing document."""
    check_timing(doc)
    return {str(name): (float(e["time_ms"]["median"]), int(e["parameters"])) for name, e in doc["models"].items()}


def timing_note(doc: Mapping[str, Any]) -> str:
    """One line saying how the times and parameter counts were measured."""
    s = doc["settings"]
    when = f", {doc['date']}" if doc.get("date") else ""
    return (f"plan time / params: the planning module alone (stage-2 head(s) on given perception outputs; image-free "
            f"baselines: their whole forward), {s.get('device', '?')}, batch {s.get('batch_size', '?')}, "
            f"{s.get('threads', '?')} thread(s), {s.get('statistic', 'median')} of {s['runs']} runs after "
            f"{s.get('warmup', '?')} warm-up, all rows in one run{when}; params = that module's parameters")
