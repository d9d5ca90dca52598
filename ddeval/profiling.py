"""Timing spans for `ddeval benchmark`: forward hooks on named submodules and a `section` context the models call.

Both are no-ops (one global read) unless a :class:`SpanRecorder` is active. A span opened while another is open is
its child, so per-module times nest (frame > motion_plan_head > denoise) and each parent's unattributed remainder is
its time less its children's. Times are milliseconds: ``time.perf_counter`` on the CPU; CUDA events on a CUDA
device, read after one ``torch.cuda.synchronize()`` per iteration (so the spans do not serialise the GPU work).
"""
from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple

import torch
from torch import nn

from ddeval.errors import InputError

_ACTIVE: Optional["SpanRecorder"] = None


@contextlib.contextmanager
def section(name: str) -> Iterator[None]:
    """Time the enclosed code as span ``name`` (a child of the span open around it) while a recorder is active."""
    recorder = _ACTIVE
    if recorder is None:
        yield
        return
    recorder.open(name)
    try:
        yield
    finally:
        recorder.close(name)


#: CPU clocks: "wall" = time.perf_counter (latency); "thread-cpu" = time.thread_time, the CPU time of the calling
#: thread, which other jobs on a shared machine do not inflate (the latency of a 1-thread run on an idle core)
CPU_CLOCKS = {"wall": time.perf_counter, "thread-cpu": time.thread_time}


def check_clock(clock: str, threads: int, device: str = "cpu") -> None:
    """thread-cpu measures one thread: refuse it with other than one torch thread on the CPU (InputError)."""
    if clock == "thread-cpu" and device == "cpu" and threads != 1:
        raise InputError("--clock thread-cpu", "--threads 1 (it times the main thread's CPU only)",
                         f"--threads {threads}", "add --threads 1, or use --clock wall")


class Clock:
    """Time stamps of one device: a CPU clock (``CPU_CLOCKS``) on the CPU, recorded CUDA events on a CUDA device."""

    def __init__(self, device: torch.device, cpu_clock: str = "wall"):
        self.cuda = device.type == "cuda"
        self._cpu = CPU_CLOCKS[cpu_clock]

    def stamp(self) -> Any:
        if self.cuda:
            event = torch.cuda.Event(enable_timing=True)
            event.record()
            return event
        return self._cpu()

    def sync(self) -> None:
        """Wait for the device (CUDA) so that every recorded event can be read."""
        if self.cuda:
            torch.cuda.synchronize()

    def elapsed_ms(self, start: Any, end: Any) -> float:
        return float(start.elapsed_time(end)) if self.cuda else (end - start) * 1e3


@dataclass
class Span:
    """One timed call: its path (names from the root, "/"-joined), and its start / end stamps."""

    path: str
    start: Any
    end: Any = None


class SpanRecorder:
    """Collects the spans of one iteration at a time (``begin`` ... ``end``); active between ``__enter__`` and
    ``__exit__`` (one recorder at a time)."""

    def __init__(self, clock: Clock):
        self.clock = clock
        self._spans: List[Span] = []
        self._stack: List[Span] = []

    def __enter__(self) -> "SpanRecorder":
        global _ACTIVE
        if _ACTIVE is not None:
            raise RuntimeError("a SpanRecorder is already active")
        _ACTIVE = self
        return self

    def __exit__(self, *exc: Any) -> None:
        global _ACTIVE
        _ACTIVE = None

    def open(self, name: str) -> None:
        parent = self._stack[-1].path + "/" if self._stack else ""
        span = Span(parent + name, self.clock.stamp())
        self._stack.append(span)
        self._spans.append(span)

    def close(self, name: str) -> None:
        if not self._stack or not self._stack[-1].path.endswith(name):
            open_path = self._stack[-1].path if self._stack else "nothing"
            raise RuntimeError(f"span {name!r} closed while {open_path!r} is open")
        self._stack.pop().end = self.clock.stamp()

    def begin(self) -> None:
        """Start an iteration: forget the spans of the previous one."""
        self._spans, self._stack = [], []

    def end(self) -> List[Tuple[str, float]]:
        """Finish an iteration: (path, ms) of every span in call order (after one device synchronisation)."""
        if self._stack:
            raise RuntimeError(f"iteration ended with span {self._stack[-1].path!r} still open")
        self.clock.sync()
        return [(s.path, self.clock.elapsed_ms(s.start, s.end)) for s in self._spans]


def hook_modules(model: nn.Module, names: Sequence[str]) -> List[Any]:
    """Forward pre / post hooks that make each named submodule of ``model`` a span named after it (its last name
    part); returns the handles (``handle.remove()`` takes them off). Unknown names raise KeyError."""
    modules = dict(model.named_modules())
    handles = []
    for name in names:
        if name not in modules:
            raise KeyError(name)
        label = name.rsplit(".", 1)[-1]
        handles.append(modules[name].register_forward_pre_hook(_opener(label)))
        handles.append(modules[name].register_forward_hook(_closer(label), always_call=True))
    return handles


def _opener(label: str):
    def pre_hook(_module: nn.Module, _args: Any) -> None:
        if _ACTIVE is not None:
            _ACTIVE.open(label)
    return pre_hook


def _closer(label: str):
    def post_hook(_module: nn.Module, _args: Any, _out: Any) -> None:
        if _ACTIVE is not None:
            _ACTIVE.close(label)
    return post_hook


def per_iteration_totals(spans: Sequence[Tuple[str, float]]) -> Dict[str, Tuple[float, int]]:
    """{row: (ms summed over its calls, calls)} of one iteration; the k-th call of a path that is called more than
    once is also its own row ``path#k`` (k from 1), e.g. each denoising call of a diffusion decoder."""
    totals: Dict[str, Tuple[float, int]] = {}
    seen: Dict[str, int] = {}
    for path, ms in spans:
        seen[path] = seen.get(path, 0) + 1
        total, calls = totals.get(path, (0.0, 0))
        totals[path] = (total + ms, calls + 1)
    counts = dict(seen)
    seen.clear()
    for path, ms in spans:
        if counts[path] > 1:
            seen[path] = seen.get(path, 0) + 1
            totals[f"{path}#{seen[path]}"] = (ms, 1)
    return totals
