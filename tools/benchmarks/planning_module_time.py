"""Benchmark: the planning module's forward time per sample and its parameter count, for several models in one run.

The planning module is the stage-2 head(s) on given perception outputs: the model's `planning_module()` when it has
one, else its `motion_plan_head` (SparseDrive, DiffusionDrive: motion + planning, without decoding / collision
rescoring); an image-free baseline (neither) is timed whole, `model(batch)`. Each model runs over the first
`--frames` frames of the split's first scene (after `reset()`, eval mode, batch 1); a forward pre-hook records the
planning module's inputs at the last frame, and those inputs are fed to the module again and again: `--warmup`
untimed calls, then `--runs` timed ones (perf_counter per call). The models are timed in interleaved blocks of
`--block` calls, so a change of load on a shared machine hits every model alike. CPU, `--threads` intra-op threads
(default 1), torch inference mode. Weights do not change the time: `NAME=CONFIG` (no checkpoint) times the config's
fresh initialisation.

Data: `--infos DIR` (the `ddeval create-data` output; image models run perception on it to get the head's inputs)
and / or `--features DIR` (a `ddeval cache-features --out` folder made with the model's config: image models then
take their cached perception, no backbone pass; `--features NAME=DIR` for one model, repeatable; baselines always
read `--infos`). `--set NAME:KEY=VALUE` overrides one model's config.

    python tools/benchmarks/planning_module_time.py cv=configs/baselines/constant_velocity.py \\
        sd=configs/tiny_stage2_sparsedrive.py:work/sd2 dd=configs/tiny_stage2_diffusiondrive.py:work/dd2 \\
        --infos data/infos-mini --runs 100 --out work/planning_time.json
    ddeval compare work/*/score/metrics.json --timing work/planning_time.json --protocol sparsedrive

The JSON (`ddeval.eval.timing`, schema `ddeval.planning_module_time` v1): settings, environment, data, and per
model its config, checkpoint, module, class, `parameters` and `time_ms` {median, mean, p10, p90, min, max}.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import platform
import sys
import time
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from ddeval.config import load_config
from ddeval.engine.gt_track import switch_to_gt_perception
from ddeval.engine.inference import build_model
from ddeval.engine.inputs import restricted_batch
from ddeval.engine.loaders import build_source, infer_loader
from ddeval.errors import InputError
from ddeval.eval.timing import MIN_RUNS, TIMING_SCHEMA, TIMING_VERSION, check_timing
from ddeval.fileio import atomic_write_json


@dataclasses.dataclass
class Spec:
    """One model to time: its table name, config, checkpoint (None: fresh weights) and config overrides."""

    name: str
    config: str
    checkpoint: Optional[str]
    overrides: List[str]


def parse_specs(items: Sequence[str], sets: Sequence[str]) -> List[Spec]:
    """`NAME=CONFIG[:CHECKPOINT]` items and `NAME:KEY=VALUE` overrides -> specs (names unique)."""
    specs: Dict[str, Spec] = {}
    for item in items:
        name, eq, rest = item.partition("=")
        config, _, checkpoint = rest.partition(":")
        if not eq or not name or not config:
            raise InputError(f"model {item!r}", "NAME=CONFIG or NAME=CONFIG:CHECKPOINT", repr(item))
        if name in specs:
            raise InputError(f"model {item!r}", "one entry per name", f"{name!r} twice")
        specs[name] = Spec(name, config, checkpoint or None, [])
    for item in sets:
        name, colon, override = item.partition(":")
        if not colon or name not in specs or "=" not in override:
            raise InputError(f"--set {item!r}", f"NAME:KEY=VALUE with NAME one of {list(specs)}", repr(item))
        specs[name].overrides.append(override)
    return list(specs.values())


def planning_module(model: nn.Module) -> Tuple[Optional[nn.Module], str]:
    """(module, label): `planning_module()`, else `motion_plan_head`, else (None, "whole model")."""
    if callable(getattr(model, "planning_module", None)):
        module = model.planning_module()
    else:
        module = getattr(model, "motion_plan_head", None)
    if not isinstance(module, nn.Module):
        return None, "whole model"
    label = next((n for n, m in model.named_modules() if m is module), type(module).__name__)
    return module, label


def features_for(name: str, items: Sequence[str]) -> Optional[str]:
    """The feature-cache folder of model ``name``: its `NAME=DIR` item, else a bare `DIR` item, else None."""
    own = [i.partition("=")[2] for i in items if i.partition("=")[0] == name and "=" in i]
    bare = [i for i in items if "=" not in i]
    return (own or bare or [None])[-1]


def experiment_for(spec: Spec, infos: Optional[str], features: Optional[str]) -> Any:
    """The spec's config with its data pointed at `--features` (image models) or `--infos`, batch 1."""
    exp = load_config(spec.config, spec.overrides)
    data = exp.data
    if features and data.loader in ("images", "features"):
        data = dataclasses.replace(data, loader="features", features_dir=features)
    elif infos:
        data = dataclasses.replace(data, infos_dir=infos)
    elif data.loader != "features":
        raise InputError(f"model {spec.name}", "--infos DIR (or --features DIR for an image model)", "neither")
    return dataclasses.replace(exp, data=dataclasses.replace(data, batch_size=1, num_workers=0))


def first_frames(exp: Any, split: str, frames: int) -> List[Mapping[str, Any]]:
    """The first `frames` batches (one frame each) of the split's first scene, in time order."""
    source = build_source(exp.data, split, train=False)
    scene = np.asarray(source.scene_id)
    first = np.nonzero(scene == scene[0])[0][:frames]
    return list(infer_loader(source, [[int(i)] for i in first]))


def capture_inputs(model: nn.Module, module: nn.Module, batches: Sequence[Mapping[str, Any]]
                   ) -> Tuple[tuple, dict]:
    """Run the model over the frames; the (args, kwargs) of the module's last call."""
    seen: Dict[str, Any] = {}

    def hook(_m: nn.Module, args: tuple, kwargs: dict) -> None:
        seen["call"] = (args, kwargs)

    handle = module.register_forward_pre_hook(hook, with_kwargs=True)
    try:
        model.reset()
        for batch in batches:
            model(batch)
    finally:
        handle.remove()
    if "call" not in seen:
        raise InputError(f"{type(model).__name__}(batch)", f"a call of its planning module {type(module).__name__}",
                         "none", "check that the model's eval forward runs the module it names")
    return seen["call"]


def prepare(spec: Spec, infos: Optional[str], features: Optional[str], split: Optional[str], frames: int
            ) -> Dict[str, Any]:
    """Build one model and the call to time (the planning module on captured inputs, or the whole forward)."""
    exp = experiment_for(spec, infos, features)
    if spec.checkpoint:
        model = build_model(exp, spec.checkpoint, torch.device("cpu"))["model"]
    else:
        model = exp.model.build().eval()
        switch_to_gt_perception(model, exp.data)  # loader "gt_perception": the GT track's encoders
    batches = [restricted_batch(b, model) for b in first_frames(exp, split or exp.data.test_split, frames)]
    module, label = planning_module(model)
    try:
        with torch.inference_mode():
            if module is None:
                model.reset()
                for batch in batches[:-1]:
                    model(batch)
                call: Callable[[], Any] = lambda: model(batches[-1])  # noqa: E731
            else:
                args, kwargs = capture_inputs(model, module, batches)
                call = lambda: module(*args, **kwargs)  # noqa: E731
    except (KeyError, TypeError, RuntimeError, AttributeError) as exc:
        raise InputError(f"model {spec.name}: {type(model).__name__} on {exp.data.loader!r} batches",
                         "a forward pass", f"{type(exc).__name__}: {exc}",
                         "give it a feature cache made with its own config (--features NAME=DIR) or its live "
                         "perception on --infos (no --features for it)" if exp.data.loader == "features" else
                         None) from exc
    params = sum(p.numel() for p in (module or model).parameters())
    return {"call": call, "entry": {"config": os.path.abspath(spec.config), "checkpoint": spec.checkpoint and
                                    os.path.abspath(spec.checkpoint), "overrides": spec.overrides,
                                    "module": label, "module_class": type(module or model).__name__,
                                    "model_class": type(model).__name__, "parameters": int(params),
                                    "data": exp.data.loader}}


def time_interleaved(calls: Mapping[str, Callable[[], Any]], warmup: int, runs: int, block: int,
                     clock: Callable[[], float] = time.perf_counter) -> Dict[str, List[float]]:
    """Per model `runs` call times (ms, by `clock`) after `warmup` untimed calls, in interleaved blocks of `block`
    calls."""
    out: Dict[str, List[float]] = {name: [] for name in calls}
    for call in calls.values():
        for _ in range(warmup):
            call()
    while any(len(v) < runs for v in out.values()):
        for name, call in calls.items():
            for _ in range(min(block, runs - len(out[name]))):
                t0 = clock()
                call()
                out[name].append((clock() - t0) * 1e3)
    return out


def summary(times: Sequence[float]) -> Dict[str, float]:
    t = np.asarray(times)
    return {"median": float(np.median(t)), "mean": float(t.mean()), "p10": float(np.percentile(t, 10)),
            "p90": float(np.percentile(t, 90)), "min": float(t.min()), "max": float(t.max())}


def run(args: argparse.Namespace) -> Dict[str, Any]:
    """Prepare every model, time them in one interleaved run, return the timing document."""
    if args.runs < MIN_RUNS:
        raise InputError("--runs", f"at least {MIN_RUNS} timed runs per model", str(args.runs))
    torch.set_num_threads(args.threads)
    specs = parse_specs(args.models, args.set)
    prepared = {s.name: prepare(s, args.infos, features_for(s.name, args.features), args.split, args.frames)
                for s in specs}
    with torch.inference_mode():
        times = time_interleaved({n: p["call"] for n, p in prepared.items()}, args.warmup, args.runs, args.block)
    models = {n: dict(p["entry"], time_ms=summary(times[n]), runs=len(times[n])) for n, p in prepared.items()}
    doc = {"schema": TIMING_SCHEMA, "schema_version": TIMING_VERSION,
           "date": datetime.datetime.now().isoformat(timespec="seconds"),
           "settings": {"device": "cpu", "threads": args.threads, "batch_size": 1, "warmup": args.warmup,
                        "runs": args.runs, "block": args.block, "frames": args.frames, "statistic": "median",
                        "mode": "torch.inference_mode"},
           "environment": {"torch": torch.__version__, "python": platform.python_version(),
                           "machine": platform.machine(), "processor": platform.processor(),
                           "cpu_count": os.cpu_count(), "command": " ".join(sys.argv)},
           "data": {"infos": args.infos and os.path.abspath(args.infos),
                    "features": {s.name: features_for(s.name, args.features) for s in specs}, "split": args.split},
           "models": models}
    check_timing(doc, "planning_module_time")
    return doc


def table(doc: Mapping[str, Any]) -> str:
    """The printed table: one row per model."""
    s = doc["settings"]
    lines = [f"planning-module time per sample: cpu, batch 1, {s['threads']} thread(s), median of {s['runs']} runs "
             f"after {s['warmup']} warm-up (interleaved blocks of {s['block']})",
             "| model | module | parameters | median ms | p10 ms | p90 ms |", "|---|---|---|---|---|---|"]
    for name, m in doc["models"].items():
        t = m["time_ms"]
        lines.append(f"| {name} | {m['module']} ({m['module_class']}) | {m['parameters']:,} | {t['median']:.3f} | "
                     f"{t['p10']:.3f} | {t['p90']:.3f} |")
    return "\n".join(lines)


def publish_report(text: str, doc: Mapping[str, Any], out: Optional[str]) -> None:
    """Print a benchmark's table and, with --out, write its JSON (atomically) and say where (the scripts' ending)."""
    print(text)
    if out:
        atomic_write_json(out, doc, indent=2)
        print(f"wrote {out}")


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("models", nargs="+", metavar="NAME=CONFIG[:CHECKPOINT]",
                   help="a model to time; NAME = its run name in `ddeval compare` (metrics.json 'model')")
    p.add_argument("--infos", default=None, help="`ddeval create-data` output (the frames the models run on)")
    p.add_argument("--features", action="append", default=[], metavar="[NAME=]DIR",
                   help="`ddeval cache-features --out` folder for the image models (NAME=DIR: one model's)")
    p.add_argument("--split", default=None, help="split of the frames (default: each config's test split)")
    p.add_argument("--frames", type=int, default=3, help="frames of the first scene run before the timed call")
    p.add_argument("--warmup", type=int, default=10, help="untimed calls per model")
    p.add_argument("--runs", type=int, default=100, help=f"timed calls per model (>= {MIN_RUNS})")
    p.add_argument("--block", type=int, default=10, help="calls per model per interleaved block")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--set", action="append", default=[], metavar="NAME:KEY=VALUE", help="one model's override")
    p.add_argument("--out", default=None, help="the timing JSON for `ddeval compare --timing`")
    args = p.parse_args(argv)
    try:
        doc = run(args)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    publish_report(table(doc), doc, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
