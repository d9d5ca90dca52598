"""Benchmark: the pure-PyTorch deformable aggregation at batch 1 ... 64 and at two input sizes.

The block is the detection head's (`DeformableFeatureAggregation` of `ddeval_plugins.sparse_perception`, reference
widths: D = 256, 8 groups, 4 FPN levels at strides 4 / 8 / 16 / 32, 6 cameras, 13 key points = 7 fixed + 6
learnable) with `--anchors` anchors, random features, the synthetic cameras of `ddeval benchmark`, eval mode,
`torch.inference_mode`, fresh weights with a random (not zero) weights_fc so that every point counts.

* **batch sweep** (`--batches`): each batch size runs in a child process (so that its peak resident set is its own):
  time per call (median of `--iters` after one warm-up), the peak RSS over the calls less the RSS before them (the
  working memory, MiB), the inputs' size, and the largest element count of any tensor the call makes against 2^31
  (where int32 indexing would overflow); "no index overflow" is checked by value: the outputs of the first and the
  last sample of the batch equal those of the same samples run alone (max abs difference printed). A line fitted
  to working memory against the batch (least squares) gives MiB per sample and the residual.
* **input size** (`--sizes`): batch 1 at each W x H in this process, one after the other, and their time ratio.

    python tools/benchmarks/deformable_scale.py --threads 1 --input 704x256 --anchors 900 --batches 1 2 4 8
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from ddeval.engine.bench_frames import camera_projections
from ddeval.engine.benchmark import reset_peak_memory
from ddeval.errors import InputError
from ddeval.profiling import CPU_CLOCKS, check_clock
from planning_module_time import publish_report
from ddeval_plugins.sparse_perception.deformable import DeformableFeatureAggregation
from ddeval_plugins.sparse_perception.keypoints import BoxKeyPointsGenerator

D, GROUPS, CAMS, STRIDES = 256, 8, 6, (4, 8, 16, 32)
INT32_LIMIT = 2 ** 31 - 1


def parse_size(text: str) -> Tuple[int, int]:
    w, _, h = text.lower().partition("x")
    return int(w), int(h)


def block(seed: int = 0) -> DeformableFeatureAggregation:
    """The detection head's DFA block at the reference widths, eval mode, weights_fc random (not the zero init)."""
    torch.manual_seed(seed)
    dfa = DeformableFeatureAggregation(BoxKeyPointsGenerator(embed_dims=D, num_learnable_pts=6), embed_dims=D,
                                       num_groups=GROUPS, num_levels=len(STRIDES), num_cams=CAMS)
    torch.nn.init.normal_(dfa.weights_fc.weight, std=0.02)
    return dfa.eval()


def inputs(batch: int, anchors: int, wh: Tuple[int, int], seed: int = 1) -> Dict[str, Any]:
    """Random instance features, anchors (boxes within 50 m, 11 values), features of the FPN levels, cameras."""
    g = torch.Generator().manual_seed(seed)
    w, h = wh
    anchor = torch.zeros(batch, anchors, 11)
    anchor[..., :2] = (torch.rand(batch, anchors, 2, generator=g) - 0.5) * 100
    anchor[..., 3:6] = torch.rand(batch, anchors, 3, generator=g).log()  # log sizes
    anchor[..., 6] = 1.0  # cos yaw
    maps = [torch.randn(batch, CAMS, D, h // s, w // s, generator=g) for s in STRIDES]
    return {"instance_feature": torch.randn(batch, anchors, D, generator=g), "anchor": anchor,
            "anchor_embed": torch.randn(batch, anchors, D, generator=g), "feature_maps": maps,
            "projection_mat": camera_projections(w, h).expand(batch, -1, -1, -1).clone(),
            "image_wh": torch.tensor([float(w), float(h)]).expand(batch, CAMS, 2).clone()}


def largest_elements(batch: int, anchors: int, wh: Tuple[int, int], points: int = 13) -> Dict[str, int]:
    """Element counts of the largest tensors of one call: the stride-4 feature map and a level's samples."""
    w, h = wh
    return {"stride4_feature_map": batch * CAMS * D * (h // 4) * (w // 4),
            "sampled_per_level": batch * CAMS * D * anchors * points}


def time_calls(dfa: DeformableFeatureAggregation, x: Dict[str, Any], iters: int,
               clock: str = "wall") -> Tuple[List[float], torch.Tensor]:
    """One warm-up call, then `iters` timed ones (ms by `clock`, ``ddeval.profiling.CPU_CLOCKS``); the last
    output."""
    tick = CPU_CLOCKS[clock]
    with torch.inference_mode():
        out = dfa(**x)
        times = []
        for _ in range(iters):
            t0 = tick()
            out = dfa(**x)
            times.append((tick() - t0) * 1e3)
    return times, out


def _status_mib(field: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    raise RuntimeError(f"/proc/self/status has no {field}")


def child(batch: int, anchors: int, wh: Tuple[int, int], iters: int, clock: str) -> Dict[str, Any]:
    """One batch size (run in its own process): times, working memory, overflow check against single samples."""
    dfa = block()
    x = inputs(batch, anchors, wh)
    input_mib = sum(t.numel() * t.element_size() for v in x.values()
                    for t in (v if isinstance(v, list) else [v])) / 2 ** 20
    rss_before = _status_mib("VmRSS")
    reset_peak_memory(torch.device("cpu"))
    times, out = time_calls(dfa, x, iters, clock)
    working = _status_mib("VmHWM") - rss_before
    diffs = []
    with torch.inference_mode():
        for i in sorted({0, batch - 1}):
            one = {k: ([t[i:i + 1] for t in v] if isinstance(v, list) else v[i:i + 1]) for k, v in x.items()}
            diffs.append(float((dfa(**one) - out[i:i + 1]).abs().max()))
    return {"batch": batch, "median_ms": float(np.median(times)), "times_ms": times, "input_mib": input_mib,
            "working_mib": working, "max_abs_diff_vs_single": max(diffs), "finite": bool(torch.isfinite(out).all()),
            "elements": largest_elements(batch, anchors, wh)}


def sweep(batches: Sequence[int], anchors: int, wh: Tuple[int, int], iters: int, threads: int,
          clock: str) -> List[Dict]:
    """`child` for each batch size in a fresh process."""
    rows = []
    for b in batches:
        cmd = [sys.executable, os.path.abspath(__file__), "--child", str(b), "--anchors", str(anchors),
               "--input", f"{wh[0]}x{wh[1]}", "--iters", str(iters), "--threads", str(threads), "--clock", clock]
        done = subprocess.run(cmd, check=True, capture_output=True, text=True)
        rows.append(json.loads(done.stdout.splitlines()[-1]))
        r = rows[-1]
        print(f"batch {b}: {r['median_ms']:.1f} ms, working {r['working_mib']:.0f} MiB, inputs "
              f"{r['input_mib']:.0f} MiB, max |batch - single| {r['max_abs_diff_vs_single']:.2e}", flush=True)
    return rows


def memory_fit(rows: Sequence[Dict]) -> Dict[str, float]:
    """Least-squares line of working + input MiB on the batch: MiB per sample, intercept, RMS / largest residual."""
    b = np.array([r["batch"] for r in rows], dtype=float)
    m = np.array([r["working_mib"] + r["input_mib"] for r in rows])
    coef, *_ = np.linalg.lstsq(np.stack([np.ones_like(b), b], 1), m, rcond=None)
    resid = m - (coef[0] + coef[1] * b)
    return {"mib_per_sample": float(coef[1]), "intercept_mib": float(coef[0]),
            "rms_residual_mib": float(np.sqrt(np.mean(resid ** 2))), "max_abs_residual_mib": float(np.abs(resid).max())}


def sizes(size_list: Sequence[Tuple[int, int]], anchors: int, iters: int, clock: str) -> List[Dict[str, Any]]:
    """Batch 1 at each input size, in this process, one after the other."""
    dfa = block()
    rows = []
    for wh in size_list:
        times, _ = time_calls(dfa, inputs(1, anchors, wh), iters, clock)
        rows.append({"input_wh": list(wh), "median_ms": float(np.median(times)), "times_ms": times})
    return rows


def report(doc: Dict[str, Any]) -> str:
    s = doc["settings"]
    lines = [f"deformable aggregation (det block: D {D}, {GROUPS} groups, 4 levels, {CAMS} cameras, 13 points), "
             f"{s['anchors']} anchors, {s['input']} input, cpu ({s['clock']} clock), {s['threads']} thread(s), "
             f"median of {s['iters']} "
             f"calls after 1 warm-up; {doc['date']}, load average {doc['load_average_1_5_15'][0]}", "",
             "| batch | median ms | ms / sample | inputs MiB | working MiB | max abs diff vs single | largest tensor "
             "(elements / 2^31) |", "|---|---|---|---|---|---|---|"]
    for r in doc["batch_sweep"]:
        big = max(r["elements"].values())
        lines.append(f"| {r['batch']} | {r['median_ms']:.1f} | {r['median_ms'] / r['batch']:.1f} | "
                     f"{r['input_mib']:.0f} | {r['working_mib']:.0f} | {r['max_abs_diff_vs_single']:.1e} | "
                     f"{big / INT32_LIMIT:.3f} |")
    if doc.get("memory_fit"):
        f = doc["memory_fit"]
        lines += ["", f"memory (inputs + working) = {f['intercept_mib']:.0f} MiB + {f['mib_per_sample']:.1f} MiB x "
                  f"batch; residual RMS {f['rms_residual_mib']:.1f} MiB, largest {f['max_abs_residual_mib']:.1f}"]
    if doc.get("input_sizes"):
        lines += ["", "| input (batch 1) | median ms |", "|---|---|"]
        lines += [f"| {r['input_wh'][0]} x {r['input_wh'][1]} | {r['median_ms']:.1f} |" for r in doc["input_sizes"]]
        t = [r["median_ms"] for r in doc["input_sizes"]]
        lines.append(f"\nratio last / first size: {t[-1] / t[0]:.2f}x (same process)")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", type=int, nargs="*", default=[1, 2, 4, 8, 16, 32, 64])
    p.add_argument("--anchors", type=int, default=900)
    p.add_argument("--input", default="704x256", help="W x H of the batch sweep")
    p.add_argument("--sizes", nargs="*", default=["704x256", "1408x512"], help="W x H of the input-size runs")
    p.add_argument("--size-anchors", type=int, default=900, help="anchors of the input-size runs")
    p.add_argument("--iters", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--clock", choices=sorted(CPU_CLOCKS), default="wall",
                   help="wall (perf_counter) or thread-cpu (the main thread's CPU time; with --threads 1)")
    p.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--out", default=None, help="the JSON")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.child is not None:
        print(json.dumps(child(args.child, args.anchors, parse_size(args.input), args.iters, args.clock)))
        return 0
    import datetime

    doc: Dict[str, Any] = {"schema": "ddeval.deformable_scale", "schema_version": 1,
                           "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                           "load_average_1_5_15": [round(v, 2) for v in os.getloadavg()],
                           "settings": {"anchors": args.anchors, "input": args.input, "iters": args.iters,
                                        "threads": args.threads, "clock": args.clock, "sizes": args.sizes,
                                        "size_anchors": args.size_anchors, "torch": torch.__version__}}
    try:
        check_clock(args.clock, args.threads)
    except InputError as exc:
        p.error(str(exc))
    doc["batch_sweep"] = sweep(args.batches, args.anchors, parse_size(args.input), args.iters, args.threads,
                               args.clock)
    doc["memory_fit"] = memory_fit(doc["batch_sweep"]) if len(doc["batch_sweep"]) > 1 else None
    doc["input_sizes"] = sizes([parse_size(s) for s in args.sizes], args.size_anchors, args.iters, args.clock)
    publish_report(report(doc), doc, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
