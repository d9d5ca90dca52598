"""Benchmark: the planners side by side in one run, and the per-step / per-sample cost of DiffusionDrive fitted.

Planners (the planning module alone, `motion_plan_head`, on the same captured perception outputs, as
`planning_module_time.py` times it; decoding and rescoring excluded): SparseDrive's planner (`--sparsedrive`
config), and on the `--diffusiondrive` config: the vanilla diffusion policy (`prior="gaussian"`, DDIM from
t = 999, 20 steps, 20 samples), the truncated single-layer decoder (`num_cascade=1`), DiffusionDrive with steps
1 / 2 / 3 / 5 (6 samples) and with n_infer 6 / 18 / 40 / 80 (2 steps). The head inputs are captured with a forward
pre-hook while the base model runs `--frames` frames (synthetic frames of the configured size, or `--data` real
ones); every planner's head (built from its config, fresh weights: the time does not depend on them) is then
called on them: `--warmup` untimed calls, `--runs` timed ones, the planners interleaved in blocks of `--block`.

Each timed call also records the diffusion heads' `sampling` span (`ddeval.profiling.section`): the denoising
loop alone (noise, the decoder calls, the schedule's arithmetic), which is what the paper's "Plan Module Time"
counts (step time x steps, Tab. 1); the whole module adds part 1's interaction and the context, the same for every
diffusion row. Both are reported, with both ratios.

Fit (least squares over the DiffusionDrive rows, which share the 2-layer decoder), of the module time and of the
sampling time: ``t = base + steps * (per_step + per_sample * n_infer)``: the cost outside the decoder calls, the
cost of a decoder call that does not grow with the samples, and of one sample in one call; the residual is printed
(RMS and the largest, ms). The vanilla row is then predicted from the module fit (20 x 20) as a check, and the
ratios vanilla 20 steps / DiffusionDrive 2 steps are taken from this run's medians.

    python tools/benchmarks/planners_time.py --threads 1 --runs 20 --out work/planners.json
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import platform
import sys
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from planning_module_time import capture_inputs, publish_report, summary, time_interleaved

from ddeval.config import load_config
from ddeval.engine.bench_frames import real_stream, synthetic_stream
from ddeval.engine.inputs import restricted_batch
from ddeval.errors import InputError
from ddeval.profiling import CPU_CLOCKS, Clock, SpanRecorder, check_clock, per_iteration_totals

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
FRESH = ["model.det_anchors=None", "model.map_anchors=None", "model.motion_anchors=None", "model.plan_anchors=None",
         "model.init_from=None", "model.pretrained=None"]
VANILLA = ["model.prior='gaussian'", "model.t_trunc=1000", "model.schedule='ddim'", "model.t_start=999",
           "model.steps=20", "model.n_infer=20"]


@dataclasses.dataclass
class Planner:
    """One row: name, which base config ("sparsedrive" | "diffusiondrive"), its overrides, and for the fit its
    decoder calls (steps) and samples (None: not a DiffusionDrive fit row)."""

    name: str
    base: str
    overrides: List[str]
    steps: Optional[int] = None
    samples: Optional[int] = None
    fit: bool = False


def planners(step_list: Sequence[int], sample_list: Sequence[int]) -> List[Planner]:
    """The issue's rows: SparseDrive, vanilla DP 20 steps, truncated single layer, DiffusionDrive steps x 6 samples
    and 2 steps x n_infer (the shared (2, 6) row once)."""
    rows = [Planner("sparsedrive", "sparsedrive", []),
            Planner("vanilla_dp_20steps", "diffusiondrive", VANILLA, 20, 20),
            Planner("truncated_single_layer", "diffusiondrive", ["model.num_cascade=1"], 2, 6)]
    pairs = [(s, 6) for s in step_list] + [(2, n) for n in sample_list]
    for s, n in dict.fromkeys(pairs):
        rows.append(Planner(f"diffusiondrive_s{s}_n{n}", "diffusiondrive", [f"model.steps={s}", f"model.n_infer={n}"],
                            s, n, fit=True))
    return rows


def frames_for(experiment: Any, data: Optional[str], count: int) -> List[Mapping[str, Any]]:
    """The first `count` frames (batch 1) of the synthetic stream or of `data`'s test split."""
    wh = tuple(experiment.data.input_size)
    stream = synthetic_stream(1, wh) if data is None else real_stream(experiment, data, experiment.data.test_split, 1)
    return [frame for _, (frame, _) in zip(range(count), stream)]


def head_call(model: nn.Module, frames: Sequence[Mapping[str, Any]]) -> Tuple[tuple, dict]:
    """The (args, kwargs) of the model's `motion_plan_head` at the last of `frames` (after `reset()`)."""
    batches = [restricted_batch(f, model) for f in frames]
    with torch.inference_mode():
        return capture_inputs(model, model.motion_plan_head, batches)


def build_head(config: str, overrides: Sequence[str], seed: int) -> Tuple[nn.Module, int]:
    """The planning head of a config (fresh weights from `seed`, eval mode) and its parameter count."""
    torch.manual_seed(seed)
    model = load_config(config, list(FRESH) + list(overrides)).model.build().eval()
    head = model.motion_plan_head
    return head, sum(p.numel() for p in head.parameters())


def prepare(args: argparse.Namespace, rows: Sequence[Planner]) -> Dict[str, Dict[str, Any]]:
    """Per planner its timed call on the inputs captured from its base model's perception, and its entry."""
    configs = {"sparsedrive": args.sparsedrive, "diffusiondrive": args.diffusiondrive}
    captured: Dict[str, Tuple[tuple, dict]] = {}
    for base, path in configs.items():
        exp = load_config(path, FRESH + args.set)
        torch.manual_seed(args.seed)
        model = exp.model.build().eval()
        captured[base] = head_call(model, frames_for(exp, args.data, args.frames))
        del model
        print(f"captured the {base} head's inputs", file=sys.stderr, flush=True)
    prepared: Dict[str, Dict[str, Any]] = {}
    for row in rows:
        head, params = build_head(configs[row.base], args.set + row.overrides, args.seed)
        call_args, call_kwargs = captured[row.base]
        print(f"built {row.name}", file=sys.stderr, flush=True)
        prepared[row.name] = {"call": _bound(head, call_args, call_kwargs),
                              "entry": {"base": os.path.abspath(configs[row.base]), "overrides": row.overrides,
                                        "steps": row.steps, "samples": row.samples, "fit": row.fit,
                                        "parameters": params, "module": type(head).__name__}}
    return prepared


def _bound(head: nn.Module, call_args: tuple, call_kwargs: dict) -> Callable[[], Any]:
    return lambda: head(*call_args, **call_kwargs)


SAMPLING = "sampling"  # the diffusion heads' denoising-loop span (plugins: DiffusionPlanningHead.forward)


def span_ms(spans: Sequence[Tuple[str, float]], name: str) -> Tuple[Optional[float], int]:
    """(ms summed over the top-level spans called `name`, or None if there is none; how many `name/denoise`
    decoder calls they hold) of one call's spans."""
    totals = per_iteration_totals(spans)
    top = totals.get(name)
    return (top[0] if top else None), totals.get(f"{name}/denoise", (0.0, 0))[1]


def recording(calls: Mapping[str, Callable[[], Any]], recorder: SpanRecorder,
              out: Dict[str, List[Tuple[Optional[float], int]]]) -> Dict[str, Callable[[], Any]]:
    """Each call wrapped so that its `sampling` span (ms, decoder calls) is appended to out[name] per call."""
    def wrapped(name: str, call: Callable[[], Any]) -> Callable[[], Any]:
        def run_one() -> Any:
            recorder.begin()
            result = call()
            out[name].append(span_ms(recorder.end(), SAMPLING))
            return result
        return run_one
    for name in calls:
        out[name] = []
    return {name: wrapped(name, call) for name, call in calls.items()}


def fit_costs(rows: Sequence[Mapping[str, Any]], key: str = "time_ms") -> Dict[str, Any]:
    """Least squares of the rows' `key` median (ms) on [1, steps, steps x samples]: base, per_step, per_sample
    (ms), residuals."""
    x = np.array([[1.0, r["steps"], r["steps"] * r["samples"]] for r in rows])
    y = np.array([r[key]["median"] for r in rows])
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    resid = y - x @ coef
    return {"base_ms": float(coef[0]), "per_step_ms": float(coef[1]), "per_sample_step_ms": float(coef[2]),
            "rms_residual_ms": float(np.sqrt(np.mean(resid ** 2))), "max_abs_residual_ms": float(np.abs(resid).max()),
            "rows": [r["name"] for r in rows], "residual_ms": [float(v) for v in resid]}


def predict(fit: Mapping[str, float], steps: int, samples: int) -> float:
    return fit["base_ms"] + steps * (fit["per_step_ms"] + fit["per_sample_step_ms"] * samples)


def run(args: argparse.Namespace) -> Dict[str, Any]:
    torch.set_num_threads(args.threads)
    rows = planners(args.steps, args.samples)
    prepared = prepare(args, rows)
    recorded: Dict[str, List[Tuple[Optional[float], int]]] = {}
    with torch.inference_mode(), SpanRecorder(Clock(torch.device("cpu"), args.clock)) as recorder:
        calls = recording({n: p["call"] for n, p in prepared.items()}, recorder, recorded)
        times = time_interleaved(calls, args.warmup, args.runs, args.block, CPU_CLOCKS[args.clock])
    models = {n: dict(p["entry"], name=n, time_ms=summary(times[n]), runs=len(times[n]),
                      **_sampling_entry(recorded[n][-len(times[n]):])) for n, p in prepared.items()}
    fit_rows = [m for m in models.values() if m["fit"]]
    fit, sampling_fit = fit_costs(fit_rows), fit_costs(fit_rows, "sampling_ms")
    for m in models.values():
        if m["steps"] is not None:
            m["fit_ms"] = predict(fit, m["steps"], m["samples"])
    vanilla, truncated = models["vanilla_dp_20steps"], models.get("diffusiondrive_s2_n6")
    ratio = vanilla["time_ms"]["median"] / truncated["time_ms"]["median"] if truncated else None
    sampling_ratio = (vanilla["sampling_ms"]["median"] / truncated["sampling_ms"]["median"]) if truncated else None
    return {"schema": "ddeval.planners_time", "schema_version": 1,
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "settings": {"threads": args.threads, "clock": args.clock, "warmup": args.warmup, "runs": args.runs,
                         "block": args.block,
                         "frames": args.frames, "data": args.data and os.path.abspath(args.data),
                         "frames_kind": "real" if args.data else "synthetic", "set": args.set, "seed": args.seed},
            "environment": {"torch": torch.__version__, "python": platform.python_version(),
                            "cpu": _cpu(), "cpu_count": os.cpu_count(),
                            "load_average_1_5_15": [round(v, 2) for v in os.getloadavg()],
                            "command": " ".join(sys.argv)},
            "models": models, "fit": fit, "sampling_fit": sampling_fit, "ratio_vanilla20_over_truncated2": ratio,
            "sampling_ratio_vanilla20_over_truncated2": sampling_ratio}


def _sampling_entry(recorded: Sequence[Tuple[Optional[float], int]]) -> Dict[str, Any]:
    """{"sampling_ms": summary, "decoder_calls": per call} of a diffusion row's timed calls; {} for a row without
    a sampling span (SparseDrive's planner)."""
    if not recorded or recorded[0][0] is None:
        return {}
    calls = {c for _, c in recorded}
    if len(calls) != 1:
        raise RuntimeError(f"the decoder-call count changed between calls: {sorted(calls)}")
    return {"sampling_ms": summary([ms for ms, _ in recorded]), "decoder_calls": calls.pop()}


def _cpu() -> str:
    from ddeval.engine.benchmark import _cpu_name

    return _cpu_name()


def table(doc: Mapping[str, Any]) -> str:
    s, f = doc["settings"], doc["fit"]
    lines = [f"planning module (motion_plan_head) per frame, batch 1, cpu ({s['clock']} clock), {s['threads']} "
             f"thread(s), median of "
             f"{s['runs']} runs after {s['warmup']} warm-up, interleaved blocks of {s['block']}; "
             f"{s['frames_kind']} frames; {doc['date']}, load average {doc['environment']['load_average_1_5_15'][0]}",
             "", "| planner | steps | samples | parameters | module median ms | p10 ms | p90 ms | fit ms | "
             "sampling median ms | decoder calls | ms per call |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, m in doc["models"].items():
        t = m["time_ms"]
        fit = f"{m['fit_ms']:.1f}" if "fit_ms" in m else ""
        loop = (f"{m['sampling_ms']['median']:.1f} | {m['decoder_calls']} | "
                f"{m['sampling_ms']['median'] / m['decoder_calls']:.1f}") if "sampling_ms" in m else " | | "
        lines.append(f"| {name} | {m['steps'] or ''} | {m['samples'] or ''} | {m['parameters']:,} | "
                     f"{t['median']:.1f} | {t['p10']:.1f} | {t['p90']:.1f} | {fit} | {loop} |")
    lines.append("")
    for label, f in (("module", doc["fit"]), ("sampling", doc.get("sampling_fit"))):
        if f:
            lines.append(f"{label} fit over the {len(f['rows'])} DiffusionDrive rows: t = {f['base_ms']:.1f} ms + "
                         f"steps x ({f['per_step_ms']:.2f} ms + {f['per_sample_step_ms']:.3f} ms x samples); "
                         f"residual RMS {f['rms_residual_ms']:.2f} ms, largest {f['max_abs_residual_ms']:.2f} ms")
    for label, key in (("module", "ratio_vanilla20_over_truncated2"),
                       ("sampling (denoising loop)", "sampling_ratio_vanilla20_over_truncated2")):
        if doc.get(key) is not None:
            lines.append(f"vanilla DP 20 steps / DiffusionDrive 2 steps, {label} (medians of this run): "
                         f"{doc[key]:.1f}x")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sparsedrive", default=os.path.join(ROOT, "configs", "sparsedrive_small_stage2.py"))
    p.add_argument("--diffusiondrive", default=os.path.join(ROOT, "configs", "diffusiondrive_small_stage2.py"))
    p.add_argument("--data", default=None, help="a create-data folder (default: synthetic frames)")
    p.add_argument("--frames", type=int, default=2, help="frames run before the captured call")
    p.add_argument("--steps", type=int, nargs="+", default=[1, 2, 3, 5])
    p.add_argument("--samples", type=int, nargs="+", default=[6, 18, 40, 80])
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--block", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--clock", choices=sorted(CPU_CLOCKS), default="wall",
                   help="wall (perf_counter) or thread-cpu (the main thread's CPU time; with --threads 1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="an override of both configs")
    p.add_argument("--out", default=None, help="the JSON")
    args = p.parse_args(argv)
    try:
        check_clock(args.clock, args.threads)
    except InputError as exc:
        p.error(str(exc))
    doc = run(args)
    publish_report(table(doc), doc, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
