"""Training logs: one JSON object per line (``WORK_DIR/log.jsonl``) and a tqdm bar with the loss and the ETA.

Only rank 0 writes. Each line is flushed when written; after a crash, :meth:`JsonlLog.truncate_after` drops the
records past the checkpoint a resumed run restarts from (and a torn last line), so the log of a resumed run reads
like the log of an uninterrupted one.

Record kinds (``"event"``): ``"train"`` (every ``log_interval`` iterations: ``iter`` completed, ``lr`` per group,
interval means of every loss, ``grad_norm``, ``sec_per_iter``, ``data_sec_per_iter``, ``eta_sec``, ``skipped``),
``"nonfinite"`` (a skipped step: its ``iter`` and losses), ``"overflow"`` (an fp16 loss-scale skip),
``"checkpoint"`` (``iter``, ``path``), ``"start"`` / ``"resume"`` / ``"end"``.
"""
from __future__ import annotations

import json
import logging
import math
import os
import time
from typing import Any, Dict, List, Mapping, Optional

from tqdm import tqdm

from ddeval.fileio import atomic_write_text

log = logging.getLogger("ddeval")


def _jsonable_float(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)  # JSON has no nan / inf: keep them readable as strings
    return value


def _clean(record: Mapping[str, Any]) -> Dict[str, Any]:
    out: Dict[str, Any] = {}
    for key, value in record.items():
        if isinstance(value, Mapping):
            out[key] = _clean(value)
        elif isinstance(value, list):
            out[key] = [_jsonable_float(v) for v in value]
        else:
            out[key] = _jsonable_float(value)
    return out


class JsonlLog:
    """Append-only JSONL file (a no-op when ``enabled`` is False, e.g. on ranks other than 0)."""

    def __init__(self, path: str, enabled: bool = True):
        self.path = path
        self.enabled = enabled

    def write(self, record: Mapping[str, Any]) -> None:
        """Append one record (with the wall-clock ``time``) and flush it."""
        if not self.enabled:
            return
        line = json.dumps({"time": round(time.time(), 3), **_clean(record)}, allow_nan=False)
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(line + "\n")
            f.flush()

    def truncate_after(self, iteration: int) -> int:
        """Drop records with ``iter > iteration`` and unreadable lines; returns how many were dropped."""
        if not self.enabled or not os.path.exists(self.path):
            return 0
        kept: List[str] = []
        dropped = 0
        with open(self.path, encoding="utf-8") as f:
            for line in f:
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    dropped += 1
                    continue
                if isinstance(rec, dict) and int(rec.get("iter", 0)) > iteration:
                    dropped += 1
                    continue
                kept.append(line if line.endswith("\n") else line + "\n")
        atomic_write_text(self.path, "".join(kept))
        return dropped


def read_jsonl(path: str, event: Optional[str] = None) -> List[Dict[str, Any]]:
    """All records of a JSONL log (optionally only those of one ``event``)."""
    with open(path, encoding="utf-8") as f:
        records = [json.loads(line) for line in f if line.strip()]
    return [r for r in records if event is None or r.get("event") == event]


class Meter:
    """Interval means of scalar values plus timing, for the ``train`` records and the ETA."""

    def __init__(self) -> None:
        self.sums: Dict[str, float] = {}
        self.count = 0
        self.data_time = 0.0
        self.started = time.perf_counter()

    def add(self, values: Mapping[str, float], data_time: float) -> None:
        """Accumulate one finished step's values and its data-loading seconds."""
        for key, value in values.items():
            self.sums[key] = self.sums.get(key, 0.0) + float(value)
        self.count += 1
        self.data_time += data_time

    def summary(self, iterations: int) -> Dict[str, Any]:
        """Means since the last reset, seconds per iteration over ``iterations`` steps (skipped ones included)."""
        elapsed = time.perf_counter() - self.started
        out: Dict[str, Any] = {k: v / max(self.count, 1) for k, v in self.sums.items()}
        out["sec_per_iter"] = elapsed / max(iterations, 1)
        out["data_sec_per_iter"] = self.data_time / max(iterations, 1)
        return out

    def reset(self) -> None:
        """Start a new interval."""
        self.__init__()  # type: ignore[misc]


class Progress:
    """A tqdm bar over iterations (rank 0, unless quiet) showing the last loss and lr; tqdm prints the ETA."""

    def __init__(self, total: int, initial: int, enabled: bool, desc: str = "train"):
        self.bar = tqdm(total=total, initial=initial, desc=desc, unit="it", dynamic_ncols=True,
                        disable=not enabled, smoothing=0.05)

    def update(self, loss: float, lr: float) -> None:
        """Advance one iteration."""
        self.bar.set_postfix_str(f"loss={loss:.4g} lr={lr:.3g}", refresh=False)
        self.bar.update(1)

    def close(self) -> None:
        """Close the bar."""
        self.bar.close()


def eta_seconds(sec_per_iter: float, remaining: int) -> float:
    """Seconds left at ``sec_per_iter`` for ``remaining`` iterations."""
    return max(0.0, sec_per_iter * remaining)
