"""Benchmark: time per stage-2 training iteration, joint (the reference: images, perception trained too) vs
planner-only on cached features (`ddeval cache-features` + `data.loader="features"`), in one run, same config.

Both runs train the same config for the same iterations from the same stage-1 weights, one process; the time per
iteration is the mean of the logged `sec_per_iter` (wall time, data loading included) over the iterations after
`--warmup`. Also prints the cache's build time and bytes per sample. Without `--infos` the tiny synthetic dataset is
generated in a temporary folder; without `--stage1` the weights are the config's fresh initialisation (timing does
not depend on them). `--sizes-only` builds the cache of one split and prints its bytes per sample, nothing else
(e.g. at reference size: `--config configs/sparsedrive_small_stage2.py --sizes-only --set model.det_anchors=None
--set model.map_anchors=None --set model.motion_anchors=None --set model.plan_anchors=None`).

    python tools/benchmarks/stage2_iteration_time.py                              # configs/tiny_stage2.py
    python tools/benchmarks/stage2_iteration_time.py --infos data/infos-mini --stage1 work/s1 --iterations 40
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from typing import Any, Dict, List

import numpy as np
import torch

from ddeval.config import load_config
from ddeval.engine import checkpoint as ck
from ddeval.engine.features import cache_features
from ddeval.engine.train import train

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def tiny_infos(folder: str) -> str:
    """The tiny synthetic dataset (2 scenes x 10 keyframes) and its infos, made in ``folder``."""
    from ddeval.data.convert import create_data
    from ddeval.synthetic.generate import make_synthetic

    root, infos = os.path.join(folder, "tiny"), os.path.join(folder, "infos")
    make_synthetic(root, "tiny", seed=0, image_size=(800, 450), workers=2, progress=False)
    create_data(root, "v1.0-mini", infos, workers=1, progress=False)
    return infos


def fresh_stage1(experiment: Any, path: str) -> str:
    """The config's freshly initialised perception weights as a bare state dict (a stand-in stage-1 file)."""
    torch.manual_seed(int(experiment.train.seed))
    model = experiment.model.build()
    prefixes = tuple(getattr(model, "init_new_prefixes", ()))
    torch.save({k: v for k, v in model.state_dict().items() if not k.startswith(prefixes)}, path)
    return path


def sec_per_iter(work_dir: str, warmup: int) -> List[float]:
    """The logged per-iteration wall times after the warm-up iterations."""
    with open(os.path.join(work_dir, "log.jsonl")) as f:
        records = [json.loads(line) for line in f if line.strip()]
    return [r["sec_per_iter"] for r in records if r.get("event") == "train" and r["iter"] > warmup]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=os.path.join(ROOT, "configs", "tiny_stage2.py"))
    p.add_argument("--infos", default=None, help="create-data output (default: the tiny synthetic set, generated)")
    p.add_argument("--stage1", default=None, help="stage-1 checkpoint or work dir (default: fresh weights)")
    p.add_argument("--iterations", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3, help="iterations left out of the mean")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda", "auto"])
    p.add_argument("--work", default=None, help="folder for the runs (default: a temporary one)")
    p.add_argument("--sizes-only", action="store_true", help="only build the cache and print bytes per sample")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    work = args.work or tempfile.mkdtemp(prefix="stage2-bench-")
    os.makedirs(work, exist_ok=True)
    infos = args.infos or tiny_infos(work)
    common = list(args.set) + [f"data.infos_dir={infos}", f"train.iterations={args.iterations}", "train.log_interval=1",
                               f"train.checkpoint_interval={args.iterations}"]
    joint = load_config(args.config, common)
    stage1 = args.stage1 or fresh_stage1(joint, os.path.join(work, "stage1.pt"))
    features_dir = os.path.join(work, "features")
    t0 = time.perf_counter()
    made = cache_features(joint, stage1, joint.data.train_split, features_dir, overwrite=True, device=args.device,
                          progress=False)
    cache_s = time.perf_counter() - t0
    print(f"cache-features {joint.data.train_split}: {made['samples']} samples in {cache_s:.1f} s, "
          f"{made['bytes_per_sample']:.0f} bytes per sample ({made['bytes'] / 1e6:.2f} MB)")
    if args.sizes_only:
        return
    init = ck.resolve_checkpoint(stage1)
    runs: Dict[str, List[float]] = {}
    for name, extra in (("joint", [f"model.init_from={init}"]),
                        ("features", ["data.loader=features", f"data.features_dir={features_dir}"])):
        exp = load_config(args.config, common + extra)
        train(exp, os.path.join(work, name), overwrite=True, device=args.device, progress=False)
        runs[name] = sec_per_iter(os.path.join(work, name), args.warmup)
    j, f = float(np.mean(runs["joint"])), float(np.mean(runs["features"]))
    print(f"{os.path.basename(args.config)}, batch {joint.data.batch_size}, {args.iterations} iterations "
          f"({len(runs['joint'])} timed), {args.threads} thread(s), {args.device}")
    print(f"joint stage 2:                  {j * 1e3:9.1f} ms / iteration")
    print(f"planner only, cached features:  {f * 1e3:9.1f} ms / iteration")
    print(f"ratio joint / features:         {j / f:9.1f} x")


if __name__ == "__main__":
    main()
