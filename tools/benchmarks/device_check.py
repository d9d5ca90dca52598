"""The checks of `tools/benchmarks/gpu_check.sh`, one subcommand each (each prints its figures; exit 1 on a failed
check, 2 on bad input):

* `fps BENCH.json ...`: FPS, frame time and the three largest modules of `ddeval benchmark` files, against a goal.
* `agree CONFIG --device D --data INFOS [--checkpoint C] [--set K=V ...]`: the same weights, frames and start noise
  (drawn on a CPU generator, handed to the model as `plan_noise`) on the CPU in fp32 and on D in fp32 and under
  fp16 autocast: the max abs differences of the plan (m), the candidates' scores, the detection scores and boxes
  (m), against stated tolerances (fp32 failures fail the check; fp16 ones are reported).
* `train-config BASE --infos INFOS --out CONFIG.py [--set K=V ...]`: a config file for 20 iterations on one
  repeated training sample (the first of the train split, its own one-record split), AMP on, no augmentation, no
  GridMask, no lr warm-up, a log line per iteration.
* `loss-falls LOG.jsonl`: every logged loss finite and, summed over the terms on from the first iteration (the
  score-gated box / line terms start at 0 and rise as the classifier learns: reported, not judged), the mean of
  the last 5 iterations below that of the first 5.
* `plans-equal A.json B.json [--tol M]`: two predictions files of the same samples write the same plans.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import sys
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch

from ddeval.config import load_config
from ddeval.engine.bench_frames import real_stream
from ddeval.engine.benchmark import build_for_benchmark, to_host
from ddeval.engine.inputs import restricted_batch
from ddeval.engine.loaders import to_device

#: (plan m, plan scores, detection scores, detection boxes m) tolerances of a device against the CPU
TOLERANCE = {"float32": {"plan_m": 1e-3, "plan_scores": 1e-4, "det_scores": 1e-4, "det_boxes_m": 1e-3},
             "float16": {"plan_m": 0.1, "plan_scores": 0.02, "det_scores": 0.02, "det_boxes_m": 0.1}}
FPS_GOAL = 16.0


# ----- fps --------------------------------------------------------------------------------------------------------

def fps_table(paths: Sequence[str], goal: float) -> str:
    lines = ["| run | device | amp | compiled | frame median ms | FPS | largest modules (median ms) |",
             "|---|---|---|---|---|---|---|"]
    for path in paths:
        with open(path) as f:
            doc = json.load(f)
        s, r = doc["settings"], doc["result"]
        top = sorted((row for row in r["rows"] if row["path"].count("/") == 1 and "unattributed" not in row["path"]),
                     key=lambda row: -row["ms"]["median"])[:3]
        modules = ", ".join(f"{row['path'].split('/')[1]} {row['ms']['median']:.1f}" for row in top)
        lines.append(f"| {os.path.basename(path)} | {doc['environment'].get('cuda_device') or s['device']} | "
                     f"{s['amp_dtype'] or 'fp32'} | {','.join(s['compile_modules']) or 'no'} | "
                     f"{r['frame_ms']['median']:.1f} | {r['fps']:.2f} | {modules} |")
    lines.append(f"\ngoal: at least {goal:g} FPS for the DiffusionDrive config on one H100 (CUDA rows only)")
    return "\n".join(lines)


# ----- agree ------------------------------------------------------------------------------------------------------

def start_noise(model: torch.nn.Module, batch_size: int, seed: int) -> Optional[torch.Tensor]:
    """(B, n_infer, T, 2) standard normal start noise from a CPU generator, or None for a model without one."""
    head = getattr(model, "motion_plan_head", None)
    if head is None or not hasattr(head, "num_modes"):
        return None
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch_size, head.num_modes, head.ego_fut_ts, 2, generator=g)


def run_frames(model: torch.nn.Module, frames: Sequence[Mapping[str, Any]], device: torch.device,
               amp: Optional[str]) -> List[Any]:
    """The model's Predictions (on the CPU) for the frames in order, after `reset()`, on `device`."""
    model.reset()
    outs = []
    context = torch.autocast(device.type, dtype=getattr(torch, amp)) if amp else torch.autocast(device.type,
                                                                                               enabled=False)
    with torch.inference_mode(), context:
        for frame in frames:
            outs.append(to_host(model(restricted_batch(to_device(frame, device), model))))
    return outs


def max_diff(a: Optional[torch.Tensor], b: Optional[torch.Tensor]) -> float:
    """max |a - b| (0 for two Nones); inf when only one is None, the shapes differ or any difference is not finite
    (a NaN must fail the tolerance, not vanish in max())."""
    if a is None and b is None:
        return 0.0
    if a is None or b is None:
        return math.inf
    d = (torch.as_tensor(a).double() - torch.as_tensor(b).double())
    if d.numel() == 0:
        return 0.0
    return float(d.abs().max()) if bool(torch.isfinite(d).all()) else math.inf


def box_match_diff(boxes_a: torch.Tensor, names_a: Sequence[str], boxes_b: torch.Tensor,
                   names_b: Sequence[str], top: int = 20) -> float:
    """For each of A's first `top` boxes, the max abs difference (centre and size, m) to the closest box of B of
    the same class; the largest over them (inf if one has no counterpart). Matching by position, not by rank: the
    scores of near-tied boxes may swap their order between devices or precisions."""
    a, b = torch.as_tensor(boxes_a).double()[:, :6], torch.as_tensor(boxes_b).double()[:, :6]
    worst = 0.0
    for i in range(min(top, len(names_a))):
        same = [j for j, name in enumerate(names_b) if name == names_a[i]]
        if not same:
            return math.inf
        d = (b[same] - a[i]).abs().amax(dim=1)
        worst = max(worst, float(d.min()) if bool(torch.isfinite(d).all()) else math.inf)
    return worst


def differences(ref: Sequence[Any], other: Sequence[Any]) -> Dict[str, float]:
    """Max abs differences over the frames: plan, plan scores, detection scores (sorted), and the boxes of the top
    20 detections, each against the closest box of the other run with the same class (`box_match_diff`)."""
    out = {"plan_m": 0.0, "plan_scores": 0.0, "det_scores": 0.0, "det_boxes_m": 0.0}
    for a, b in zip(ref, other):
        if a.plan is not None or b.plan is not None:
            out["plan_m"] = max(out["plan_m"], max_diff(a.plan and a.plan.plan, b.plan and b.plan.plan))
            out["plan_scores"] = max(out["plan_scores"], max_diff(a.plan and a.plan.scores, b.plan and b.plan.scores))
        for da, db in zip(a.detection or [], b.detection or []):
            sa, sb = torch.as_tensor(da.scores).sort(descending=True).values, torch.as_tensor(db.scores).sort(
                descending=True).values
            out["det_scores"] = max(out["det_scores"], max_diff(sa, sb))
            out["det_boxes_m"] = max(out["det_boxes_m"], box_match_diff(da.boxes, da.names, db.boxes, db.names))
    return out


def agree(args: argparse.Namespace) -> int:
    exp = load_config(args.config, args.set)
    torch.set_num_threads(args.threads)
    cpu = build_for_benchmark(exp, args.checkpoint, torch.device("cpu"), args.seed)["model"]
    device = torch.device(args.device)
    other = build_for_benchmark(exp, args.checkpoint, torch.device("cpu"), args.seed)["model"].to(device)
    stream = real_stream(exp, args.data, args.split or exp.data.test_split, 1)
    frames = []
    for i, (frame, _) in zip(range(args.frames), stream):
        noise = start_noise(cpu, 1, args.seed + i)
        frames.append(dict(frame, plan_noise=noise) if noise is not None else frame)
    ref = run_frames(cpu, frames, torch.device("cpu"), None)
    failed = False
    print(f"{type(cpu).__name__}, {args.frames} frames of {args.data}, CPU fp32 vs {device} (same weights, frames, "
          f"start noise)")
    print("| run | plan m | plan scores | det scores | det boxes m | within tolerance |\n|---|---|---|---|---|---|")
    for amp in ("float32", "float16"):
        diff = differences(ref, run_frames(other, frames, device, None if amp == "float32" else amp))
        tol = TOLERANCE[amp]
        ok = all(diff[k] <= tol[k] for k in tol)
        failed |= amp == "float32" and not ok
        cells = " | ".join(f"{diff[k]:.2e} (tol {tol[k]:g})" for k in tol)
        print(f"| {device} {amp} | {cells} | {'yes' if ok else 'NO'} |")
    return 1 if failed else 0


# ----- train-config -----------------------------------------------------------------------------------------------

TRAIN_CONFIG = '''"""Written by tools/benchmarks/gpu_check.sh: {base} on one repeated sample ({infos}), 20 iterations,
AMP, no augmentation, no GridMask, no lr warm-up, a log line per iteration."""
import dataclasses

from ddeval.config import load_config
from ddeval.data.dataset import DatasetConfig

BASE = load_config({base!r}, {overrides!r})
WH = tuple(BASE.data.input_size)
DATASET = DatasetConfig(input_wh=WH, resize_lim=(WH[0] / {src_w}, WH[0] / {src_w}), rot_lim=(0.0, 0.0),
                        rand_flip=False, photometric=False)
config = dataclasses.replace(
    BASE, name="gpu_check_train",
    model=dataclasses.replace(BASE.model, grid_mask_prob=0.0),
    data=dataclasses.replace(BASE.data, infos_dir={infos!r}, batch_size=1, num_workers=0, dataset=DATASET),
    train=dataclasses.replace(BASE.train, iterations=20, amp=True, warmup_iters=0, log_interval=1,
                              checkpoint_interval=20, scale_lr_by_batch=False, lr={lr!r}),
)
'''


def train_config(args: argparse.Namespace) -> int:
    """One-record train split (the first train sample) beside a copy of val, and the config file using it."""
    with open(os.path.join(args.infos, "train.pkl"), "rb") as f:
        obj = pickle.load(f)
    one = os.path.join(os.path.dirname(os.path.abspath(args.out)), "infos_one_sample")
    os.makedirs(one, exist_ok=True)
    with open(os.path.join(one, "train.pkl"), "wb") as f:
        pickle.dump(dict(obj, infos=obj["infos"][:1]), f)
    src_w = obj["infos"][0].get("cams", {}).get("CAM_FRONT", {}).get("width") or args.src_width
    with open(args.out, "w") as f:
        f.write(TRAIN_CONFIG.format(base=os.path.abspath(args.base), overrides=list(args.set), infos=one,
                                    src_w=int(src_w), lr=args.lr))
    print(f"wrote {args.out} (one-sample train split in {one})")
    return 0


# ----- loss-falls / plans-equal -----------------------------------------------------------------------------------

def loss_terms(train: Sequence[Mapping[str, Any]]) -> Tuple[List[str], List[str]]:
    """The logged loss terms (the total "loss" left out) split into those on from the first iteration and the
    gated ones that start at 0 (the box / line losses count only predictions whose score passes
    `cls_threshold_to_reg`: they switch on as the classifier learns, so they rise from 0 on a repeated sample)."""
    terms = [k for k in train[0] if k.startswith("loss_") and isinstance(train[0][k], (int, float))]
    on = [k for k in terms if train[0][k] > 0]
    return on, [k for k in terms if k not in on]


def loss_falls(args: argparse.Namespace) -> int:
    with open(args.log) as f:
        records = [json.loads(line) for line in f if line.strip()]
    train = [r for r in records if r.get("event") == "train"]
    skipped = [r for r in records if r.get("event") in ("nonfinite", "overflow")]
    if len(train) < 10:
        print(f"loss-falls: expected at least 10 logged iterations, found {len(train)}")
        return 1
    on, gated = loss_terms(train)
    finite = all(math.isfinite(v) for r in train for k, v in r.items() if k.startswith("loss") and
                 isinstance(v, (int, float)))
    sums = [sum(r[k] for k in on) for r in train]
    first, last = float(np.mean(sums[:5])), float(np.mean(sums[-5:]))
    print(f"{len(train)} iterations logged, skipped steps {len(skipped)}; every loss finite: "
          f"{finite}; the {len(on)} terms on from iteration 1, summed: first 5 mean {first:.4f}, last 5 mean "
          f"{last:.4f}")
    print("summed: " + " ".join(f"{t:.3f}" for t in sums))
    if gated:
        print("gated terms (0 at iteration 1, on once scores pass the threshold; not judged): "
              + ", ".join(f"{k} {train[0][k]:.3f} -> {train[-1][k]:.3f}" for k in gated))
    return 0 if finite and last < first else 1


def plans_equal(args: argparse.Namespace) -> int:
    docs = []
    for path in (args.a, args.b):
        with open(path) as f:
            docs.append(json.load(f)["results"])
    a, b = docs
    if set(a) != set(b):
        print(f"plans-equal: the files hold different samples ({len(set(a) ^ set(b))} differ)")
        return 1
    diff = max(float(np.abs(np.asarray(a[t]["plan"]) - np.asarray(b[t]["plan"])).max()) for t in a)
    print(f"{len(a)} samples; max |plan A - plan B| = {diff:.2e} m (tolerance {args.tol:g} m)")
    return 0 if diff <= args.tol else 1


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="check", required=True)
    f = sub.add_parser("fps")
    f.add_argument("files", nargs="+")
    f.add_argument("--goal", type=float, default=FPS_GOAL)
    a = sub.add_parser("agree")
    a.add_argument("config")
    a.add_argument("--device", default="cuda", choices=["cpu", "cuda"])
    a.add_argument("--data", required=True)
    a.add_argument("--split", default=None)
    a.add_argument("--checkpoint", default=None)
    a.add_argument("--frames", type=int, default=3)
    a.add_argument("--threads", type=int, default=1)
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--set", action="append", default=[])
    t = sub.add_parser("train-config")
    t.add_argument("base")
    t.add_argument("--infos", required=True)
    t.add_argument("--out", required=True)
    t.add_argument("--lr", type=float, default=3e-4)
    t.add_argument("--src-width", type=int, default=1600)
    t.add_argument("--set", action="append", default=[])
    lf = sub.add_parser("loss-falls")
    lf.add_argument("log")
    pe = sub.add_parser("plans-equal")
    pe.add_argument("a")
    pe.add_argument("b")
    pe.add_argument("--tol", type=float, default=1e-3)
    args = p.parse_args(argv)
    if args.check == "fps":
        print(fps_table(args.files, args.goal))
        return 0
    return {"agree": agree, "train-config": train_config, "loss-falls": loss_falls,
            "plans-equal": plans_equal}[args.check](args)


if __name__ == "__main__":
    sys.exit(main())
