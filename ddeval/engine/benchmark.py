"""`ddeval benchmark`: latency, FPS and peak memory of a model, per module, in eval mode on real or synthetic frames.

One iteration = one frame of B samples (6 cameras = 1 sample): the host-to-device copy of the batch, the model call
on the declared inputs (``restricted_batch``, under ``torch.inference_mode``, autocast with ``--amp``) and the
device-to-host copy of its ``Prediction``. The frame is the root span; the model's direct submodules (forward hooks,
``ddeval.profiling.hook_modules``; more with ``--modules``) and the sections the models open
(``ddeval.profiling.section``: interaction, each denoising call, decoding and rescoring) are its descendants. The
first ``--warmup`` iterations run exactly like the others and are thrown away; each of the ``--iters`` timed
iterations is counted once. Every row reports the median, p10, p90 and mean over the timed iterations; a row's
"unattributed" child is its time less its children's (mean and per iteration exact: children + unattributed =
parent). CUDA: events, one synchronisation per iteration. Memory: the peak resident set of the process over the
timed iterations (Linux ``VmHWM`` after ``clear_refs``; the process peak when that cannot be reset) and on CUDA
``torch.cuda.max_memory_allocated``.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import platform
import resource
import sys
from contextlib import nullcontext
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from ddeval.argtypes import check_output_file, non_negative_int, positive_int
from ddeval.config import load_config
from ddeval.engine.bench_frames import real_stream, synthetic_stream
from ddeval.engine.inputs import restricted_batch
from ddeval.engine.loaders import to_device
from ddeval.errors import InputError
from ddeval.fileio import atomic_write_json, atomic_write_text
from ddeval.profiling import (CPU_CLOCKS, Clock, SpanRecorder, check_clock, hook_modules, per_iteration_totals,
                              section)

SCHEMA = "ddeval.benchmark"
SCHEMA_VERSION = 1
FRAME = "frame"
UNATTRIBUTED = "unattributed"
#: the submodules `--compile` compiles by default (the dense image part), those the model has
COMPILE_DEFAULT = ("backbone", "neck")


@dataclasses.dataclass
class Settings:
    """What one benchmark run does: device, batch (frames of B samples), warm-up and timed iterations, autocast
    dtype (None: fp32), compiled submodules, extra hooked submodules, torch threads (CPU), the CPU clock
    (``ddeval.profiling.CPU_CLOCKS``; CUDA always times with events)."""

    device: str = "cpu"
    batch_size: int = 1
    warmup: int = 3
    iters: int = 10
    amp_dtype: Optional[str] = None
    compile_modules: Tuple[str, ...] = ()
    modules: Tuple[str, ...] = ()
    threads: Optional[int] = None
    seed: int = 0
    clock: str = "wall"


# ----- the model --------------------------------------------------------------------------------------------------

def build_for_benchmark(experiment: Any, checkpoint: Optional[str], device: torch.device, seed: int) -> Dict[str, Any]:
    """The model in eval mode on ``device``: the checkpoint's weights (``build_model``), else the config's fresh
    initialisation drawn from ``seed`` (the time does not depend on the weights); {"model", "weights"}."""
    if checkpoint is not None:
        from ddeval.engine.inference import build_model

        info = build_model(experiment, checkpoint, device)
        return {"model": info["model"], "weights": {"checkpoint": info["checkpoint"], "sha256": info["sha256"]}}
    torch.manual_seed(seed)
    model = experiment.model.build().to(device).eval()
    return {"model": model, "weights": {"checkpoint": None, "fresh_init_seed": seed}}


def compile_submodules(model: nn.Module, names: Sequence[str]) -> List[str]:
    """Replace the ``forward`` of each named submodule by its ``torch.compile``d version (hooks stay outside the
    compiled code); returns the names compiled. An unknown name is an InputError."""
    modules = dict(model.named_modules())
    for name in names:
        if name not in modules:
            raise InputError(f"--compile-modules {name}", f"a submodule of {type(model).__name__}",
                             "no such name", f"choose among {', '.join(n for n, _ in model.named_children())}")
        module = modules[name]
        module.forward = torch.compile(module.forward)
    return list(names)


def timed_module_names(model: nn.Module, extra: Sequence[str]) -> List[str]:
    """The model's direct submodules (a span each when called) plus the ``extra`` dotted names (InputError when
    one is not a submodule)."""
    known = dict(model.named_modules())
    bad = [n for n in extra if n not in known]
    if bad:
        raise InputError(f"--modules {','.join(bad)}", f"submodule names of {type(model).__name__}", "no such name",
                         "use dotted names from model.named_modules(), e.g. motion_plan_head.instance_queue")
    return [n for n, _ in model.named_children()] + [n for n in extra if n not in dict(model.named_children())]


def parameter_counts(model: nn.Module) -> Dict[str, int]:
    """Parameters per direct submodule and in total."""
    counts = {n: sum(p.numel() for p in m.parameters()) for n, m in model.named_children()}
    counts = {n: c for n, c in counts.items() if c}
    counts["total"] = sum(p.numel() for p in model.parameters())
    return counts


# ----- one iteration ------------------------------------------------------------------------------------------------

def to_host(obj: Any) -> Any:
    """Every tensor of a (nested: dataclasses, dicts, lists, tuples) result copied to the CPU."""
    if isinstance(obj, torch.Tensor):
        return obj.cpu()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return type(obj)(**{f.name: to_host(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init})
    if isinstance(obj, dict):
        return {k: to_host(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_host(v) for v in obj)
    return obj


def run_frame(model: nn.Module, batch: Mapping[str, Any], device: torch.device, autocast: Any) -> Any:
    """One timed frame: host-to-device copy, the model on the declared inputs, device-to-host copy of the result."""
    with section(FRAME):
        with section("host-to-device copy"):
            on_device = to_device(batch, device)
        with autocast:
            out = model(restricted_batch(on_device, model))
        with section("device-to-host copy"):
            return to_host(out)


def autocast_context(device: torch.device, amp_dtype: Optional[str]) -> Any:
    """``torch.autocast`` of ``amp_dtype`` on ``device`` (None: no autocast, fp32)."""
    if amp_dtype is None:
        return nullcontext()
    return torch.autocast(device_type=device.type, dtype=getattr(torch, amp_dtype))


def time_iterations(model: nn.Module, frames: Iterator[Tuple[Mapping[str, Any], bool]], settings: Settings,
                    progress: bool = True) -> Tuple[List[Dict[str, Tuple[float, int]]], List[int]]:
    """Per timed iteration its rows {path: (ms, calls)} (``per_iteration_totals``) and its samples (a scene's last
    real batch may be short); the model is reset at each new scene; warm-up iterations run identically and are
    dropped."""
    device = torch.device(settings.device)
    recorder = SpanRecorder(Clock(device, settings.clock))
    timed: List[Dict[str, Tuple[float, int]]] = []
    samples: List[int] = []
    total = settings.warmup + settings.iters
    bar = tqdm(range(total), desc="benchmark", unit="frame", disable=not progress)
    with recorder, torch.inference_mode():
        for i, (batch, new_scene) in zip(bar, frames):
            if new_scene:
                model.reset()
            if i == settings.warmup:
                reset_peak_memory(device)
            recorder.begin()
            run_frame(model, batch, device, autocast_context(device, settings.amp_dtype))
            spans = recorder.end()
            if i >= settings.warmup:
                timed.append(per_iteration_totals(spans))
                samples.append(len(batch["token"]) if "token" in batch else settings.batch_size)
    return timed, samples


# ----- memory -------------------------------------------------------------------------------------------------------

def reset_peak_memory(device: torch.device) -> bool:
    """Reset the peak counters (CUDA allocator; Linux process high-water mark); True when the RSS peak was reset."""
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _status_kib(field: str) -> Optional[int]:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def peak_memory(device: torch.device, rss_reset: bool) -> Dict[str, Any]:
    """Peak memory in MiB: the resident set over the timed iterations (or of the whole process), CUDA max
    allocated."""
    hwm = _status_kib("VmHWM") if rss_reset else None
    process_peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out: Dict[str, Any] = {"cpu_rss_peak_mib": round(hwm / 1024 if hwm else process_peak, 1),
                           "cpu_rss_peak_scope": "timed iterations" if hwm else "whole process",
                           "cpu_rss_process_peak_mib": round(process_peak, 1)}
    if device.type == "cuda":
        out["cuda_max_allocated_mib"] = round(torch.cuda.max_memory_allocated(device) / 2 ** 20, 1)
    return out


# ----- summary ------------------------------------------------------------------------------------------------------

def stats(values: Sequence[float]) -> Dict[str, float]:
    """median, p10, p90, mean, min, max (ms) of per-iteration times."""
    v = np.asarray(values, dtype=float)
    return {"median": float(np.median(v)), "p10": float(np.percentile(v, 10)), "p90": float(np.percentile(v, 90)),
            "mean": float(v.mean()), "min": float(v.min()), "max": float(v.max())}


def _parent(path: str) -> Optional[str]:
    return path.rsplit("/", 1)[0] if "/" in path else None


def _calls_after_their_path(paths: List[str]) -> List[str]:
    """Paths in first-call order with each ``path#k`` row right after ``path``, k ascending."""
    plain = [p for p in paths if "#" not in p]
    calls = sorted((p for p in paths if "#" in p), key=lambda p: int(p.rsplit("#", 1)[1]))
    return [q for p in plain for q in [p] + [c for c in calls if c.rsplit("#", 1)[0] == p]]


def summarise(timed: Sequence[Mapping[str, Tuple[float, int]]]) -> List[Dict[str, Any]]:
    """Rows in call order: each span path (and its ``#k`` calls) with calls per iteration, time statistics and the
    times of each timed iteration (ms, in order), and under every row with children an ``unattributed`` row (its
    time less its direct children's, per iteration)."""
    paths: List[str] = []
    for it in timed:
        paths += [p for p in it if p not in paths]
    paths = _calls_after_their_path(paths)
    n = len(timed)
    rows = []
    for path in paths:
        ms = [it.get(path, (0.0, 0))[0] for it in timed]
        calls = [it.get(path, (0.0, 0))[1] for it in timed]
        rows.append({"path": path, "calls_per_iter": float(np.mean(calls)), "ms": stats(ms), "_ms": ms})
    by_path = {r["path"]: r for r in rows}
    out: List[Dict[str, Any]] = []
    for row in rows:
        out.append(row)
        children = [r for r in rows if "#" not in r["path"] and _parent(r["path"]) == row["path"]]
        if children and "#" not in row["path"]:
            rest = [row["_ms"][i] - sum(c["_ms"][i] for c in children) for i in range(n)]
            row["_rest"] = {"path": f"{row['path']}/{UNATTRIBUTED}", "calls_per_iter": 1.0, "ms": stats(rest),
                            "_ms": rest}
    return _place_unattributed(out, by_path)


def _place_unattributed(rows: List[Dict[str, Any]], by_path: Mapping[str, Dict[str, Any]]) -> List[Dict[str, Any]]:
    """Put each ``unattributed`` row after the last descendant of its parent; drop the helper fields."""
    ordered = list(rows)
    for row in rows:
        rest = row.pop("_rest", None)
        if rest is None:
            continue
        prefix = row["path"] + "/"
        last = max(i for i, r in enumerate(ordered) if r["path"] == row["path"] or r["path"].startswith(prefix))
        ordered.insert(last + 1, rest)
    frame = by_path.get(FRAME)
    total = frame["ms"]["mean"] if frame else None
    for r in ordered:
        r["ms_per_iteration"] = [round(v, 4) for v in r.pop("_ms")]
        r["share_of_frame"] = r["ms"]["mean"] / total if total else None
    return ordered


def environment(device: torch.device) -> Dict[str, Any]:
    """Machine, versions and load: what a figure needs to be read."""
    env: Dict[str, Any] = {"python": platform.python_version(), "torch": torch.__version__,
                           "platform": platform.platform(), "machine": platform.machine(),
                           "cpu": _cpu_name(), "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                           "load_average_1_5_15": [round(x, 2) for x in os.getloadavg()],
                           "command": " ".join(sys.argv)}
    if device.type == "cuda":
        env["cuda_device"] = torch.cuda.get_device_name(device)
        env["cuda"] = torch.version.cuda
    return env


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def benchmark_model(model: nn.Module, frames: Iterator[Tuple[Mapping[str, Any], bool]], settings: Settings,
                    progress: bool = True) -> Dict[str, Any]:
    """Hook the model's submodules, run the iterations and summarise them: {"rows", "frame_ms", "fps",
    "samples_per_iteration", "timed_iterations", "memory"} (FPS = the median samples of an iteration per second at
    the median frame time)."""
    device = torch.device(settings.device)
    handles = hook_modules(model, timed_module_names(model, settings.modules))
    try:
        rss_reset = reset_peak_memory(device)
        timed, samples = time_iterations(model, frames, settings, progress)
    finally:
        for h in handles:
            h.remove()
    rows = summarise(timed)
    frame = next(r for r in rows if r["path"] == FRAME)["ms"]
    return {"rows": rows, "frame_ms": frame, "fps": 1e3 * float(np.median(samples)) / frame["median"],
            "samples_per_iteration": samples, "timed_iterations": len(timed),
            "memory": peak_memory(device, rss_reset)}


# ----- tables -------------------------------------------------------------------------------------------------------

def markdown(doc: Mapping[str, Any]) -> str:
    """The per-module table with a header naming model, machine, settings and date."""
    s, env, r = doc["settings"], doc["environment"], doc["result"]
    amp = s["amp_dtype"] or "fp32"
    head = [f"### {doc['model']['class']} ({os.path.basename(doc['config'])}), {doc['frames']['kind']} frames "
            f"{doc['frames']['input_wh'][0]} x {doc['frames']['input_wh'][1]}",
            "",
            f"{doc['date']}; {env.get('cuda_device') or env['cpu']}, {env['cpu_count']} cores, torch {env['torch']}, "
            f"{env['torch_threads']} thread(s), load average {env['load_average_1_5_15'][0]}; device {s['device']}"
            + (f" ({s['clock']} clock)" if s["device"] == "cpu" else " (CUDA events)") + ", "
            f"batch {s['batch_size']}, {amp}" + (f", compiled {', '.join(s['compile_modules'])}"
                                                  if s["compile_modules"] else "")
            + f"; {s['warmup']} warm-up + {s['iters']} timed iterations. **Frame {r['frame_ms']['median']:.1f} ms "
            f"(median), {r['fps']:.2f} FPS**; peak RSS {r['memory']['cpu_rss_peak_mib']:.0f} MiB"
            + (f", CUDA max allocated {r['memory']['cuda_max_allocated_mib']:.0f} MiB"
               if "cuda_max_allocated_mib" in r["memory"] else ""),
            "",
            "| module | calls / frame | median ms | p10 ms | p90 ms | mean ms | share |",
            "|---|---|---|---|---|---|---|"]
    for row in r["rows"]:
        depth = row["path"].count("/")
        name = row["path"].rsplit("/", 1)[-1].replace("#", " call ")
        m = row["ms"]
        share = f"{100 * row['share_of_frame']:.1f} %" if row["share_of_frame"] is not None else ""
        head.append(f"| {'· ' * depth}{name} | {row['calls_per_iter']:g} | {m['median']:.2f} | "
                    f"{m['p10']:.2f} | {m['p90']:.2f} | {m['mean']:.2f} | {share} |")
    not_run = doc.get("not_called") or []
    if not_run:
        head.append("")
        head.append(f"Submodules not called at inference: {', '.join(not_run)}.")
    return "\n".join(head)


# ----- the command --------------------------------------------------------------------------------------------------

def add_arguments(p: argparse.ArgumentParser) -> None:
    """``ddeval benchmark CONFIG [--checkpoint C] [--data DIR] [--device cpu|cuda] [--amp] [--compile] ...``."""
    p.add_argument("config", help="Python config file (configs/)")
    p.add_argument("--checkpoint", default=None,
                   help="checkpoint file or work dir (default: the config's fresh initialisation; weights do not "
                        "change the time)")
    p.add_argument("--data", default=None,
                   help="a `ddeval create-data` folder: time real frames of its --split (default: synthetic frames "
                        "of the configured input size)")
    p.add_argument("--split", default=None, help="split of --data (default: data.test_split)")
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu", help="where the model runs")
    p.add_argument("--amp", action="store_true", help="run under torch.autocast (--amp-dtype)")
    p.add_argument("--amp-dtype", choices=["float16", "bfloat16"], default="float16", help="autocast dtype")
    p.add_argument("--compile", action="store_true", help="torch.compile the --compile-modules")
    p.add_argument("--compile-modules", default=",".join(COMPILE_DEFAULT),
                   help="comma-separated submodules that --compile compiles (those the model has)")
    p.add_argument("--modules", default="", help="comma-separated extra submodules to time, e.g. "
                   "motion_plan_head.instance_queue (the direct submodules always are)")
    p.add_argument("--batch", type=positive_int, default=1, help="samples per frame (6 cameras = 1 sample)")
    p.add_argument("--iters", type=positive_int, default=10, help="timed iterations")
    p.add_argument("--warmup", type=non_negative_int, default=3, help="untimed iterations before them")
    p.add_argument("--threads", type=positive_int, default=None, help="torch intra-op CPU threads (recorded)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="seed of the fresh weights and the frames")
    p.add_argument("--clock", choices=sorted(CPU_CLOCKS), default="wall",
                   help="CPU timer: wall (latency, perf_counter) or thread-cpu (the CPU time of the main thread: "
                        "needs --threads 1; other jobs on a shared machine do not inflate it)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field")
    p.add_argument("--out", default=None, help="write the JSON here and the Markdown table beside it (.md)")
    p.add_argument("--overwrite", action="store_true", help="replace --out (and its .md) if they exist")


def settings_from(args: argparse.Namespace, model: Optional[nn.Module] = None) -> Settings:
    """The run's Settings from the command line (the compiled modules: those of --compile-modules the model has)."""
    compiled: Tuple[str, ...] = ()
    if args.compile:
        wanted = [n for n in args.compile_modules.split(",") if n]
        have = dict(model.named_modules()) if model is not None else {}
        compiled = tuple(n for n in wanted if n in have) if args.compile_modules == ",".join(COMPILE_DEFAULT) \
            else tuple(wanted)
    return Settings(device=args.device, batch_size=args.batch, warmup=args.warmup, iters=args.iters,
                    amp_dtype=args.amp_dtype if args.amp else None, compile_modules=compiled,
                    modules=tuple(n for n in args.modules.split(",") if n), threads=args.threads, seed=args.seed,
                    clock=args.clock)


def check_device(device: str) -> None:
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda", "a CUDA device", "none (torch.cuda.is_available() is False)",
                         "run with --device cpu, or on a machine with a GPU and a CUDA build of torch")


def frame_stream(experiment: Any, args: argparse.Namespace) -> Tuple[Iterator, Dict[str, Any]]:
    """The frames and their description ({"kind": "real" | "synthetic", "input_wh", ...})."""
    wh = tuple(getattr(getattr(experiment.data, "dataset", None), "input_wh", None) or experiment.data.input_size)
    if args.data is None:
        return synthetic_stream(args.batch, wh, args.seed), {"kind": "synthetic", "input_wh": list(wh)}
    split = args.split or experiment.data.test_split
    stream = real_stream(experiment, args.data, split, args.batch)
    return stream, {"kind": "real", "input_wh": list(wh), "data": os.path.abspath(args.data), "split": split}


def benchmark_document(experiment: Any, config_path: str, args: argparse.Namespace,
                       progress: bool = True) -> Dict[str, Any]:
    """Build the model, time it, return the benchmark document (schema ``ddeval.benchmark`` v1)."""
    check_device(args.device)
    check_clock(args.clock, args.threads, args.device)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    built = build_for_benchmark(experiment, args.checkpoint, device, args.seed)
    model = built["model"]
    settings = settings_from(args, model)
    compile_submodules(model, settings.compile_modules)
    frames, frame_info = frame_stream(experiment, args)
    result = benchmark_model(model, frames, settings, progress)
    called = {r["path"].split("/")[1] for r in result["rows"] if r["path"].count("/") >= 1}
    not_called = [n for n, _ in model.named_children() if n not in called]
    return {"schema": SCHEMA, "schema_version": SCHEMA_VERSION,
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "config": os.path.abspath(config_path), "overrides": list(args.set),
            "model": {"class": type(model).__name__, "parameters": parameter_counts(model), **built["weights"]},
            "frames": frame_info, "settings": dataclasses.asdict(settings),
            "environment": environment(device), "result": result, "not_called": not_called}


def markdown_path(out: str) -> str:
    return os.path.splitext(out)[0] + ".md"


def run(args: argparse.Namespace) -> int:
    """Check the outputs, load the config, benchmark, print the table (and write JSON + Markdown with --out)."""
    if args.out is not None:
        check_output_file(args.out, "--out", args.overwrite)
        check_output_file(markdown_path(args.out), "--out (its .md)", args.overwrite)
    experiment = load_config(args.config, args.set)
    doc = benchmark_document(experiment, args.config, args, progress=not getattr(args, "quiet", False))
    table = markdown(doc)
    print(table)
    if args.out is not None:
        atomic_write_json(args.out, doc, indent=2)
        atomic_write_text(markdown_path(args.out), table + "\n")
        print(f"wrote {args.out} and {markdown_path(args.out)}")
    return 0
