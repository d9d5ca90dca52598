"""Arguments and entry points of ``ddeval train``, ``ddeval test`` and ``ddeval cache-features`` (wired into
:mod:`ddeval.cli`)."""
from __future__ import annotations

import argparse
import logging
import os
from typing import Any

from ddeval.argtypes import check_input_folder, check_output_file, check_output_folder, non_negative_int, positive_int
from ddeval.config import ConfigError, load_config
from ddeval.errors import InputError

log = logging.getLogger("ddeval")


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="Python config file that defines `config = Experiment(...)` (see configs/)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. --set train.lr=3e-4 (repeatable)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto",
                   help="auto: CUDA when available (NCCL under torchrun), else CPU (gloo)")
    p.add_argument("--threads", type=positive_int, default=None, metavar="N",
                   help="torch intra-op CPU threads (default: torch's choice, or OMP_NUM_THREADS); 1 is fastest "
                        "for small models on a busy CPU")


def _set_threads(args: argparse.Namespace) -> None:
    if args.threads is not None:
        if args.threads < 1:
            raise ConfigError(f"--threads: expected a positive integer, found {args.threads}")
        import torch

        torch.set_num_threads(args.threads)


def _load_experiment(path: str, overrides: Any) -> Any:
    config = load_config(path, overrides)
    for name in ("model", "data", "train"):
        if not hasattr(config, name):
            raise ConfigError(f"config file {path}: expected `config = Experiment(model=..., data=..., train=...)` "
                              f"(ddeval.experiment), found a {type(config).__name__} without '{name}'")
    return config


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    """``ddeval train CONFIG --work-dir W [--resume | --overwrite] [--set k=v ...] [--device ...]``."""
    _add_common(p)
    p.add_argument("--work-dir", required=True, help="folder for checkpoints, log.jsonl and config.json")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--resume", action="store_true",
                      help="continue from the latest checkpoint in --work-dir (starts fresh if there is none)")
    mode.add_argument("--overwrite", action="store_true", help="delete the previous run's files in --work-dir")


def run_train(args: argparse.Namespace) -> int:
    """Load the config (with --set overrides) and train; 0 on success (errors are DdevalErrors)."""
    from ddeval.engine.train import train

    from ddeval.engine.loaders import check_split

    check_output_folder(args.work_dir, "--work-dir")
    experiment = _load_experiment(args.config, args.set)
    check_split(experiment.data, experiment.data.train_split)  # before the work dir is made
    _set_threads(args)
    result = train(experiment, args.work_dir, resume=args.resume, overwrite=args.overwrite, device=args.device,
                   progress=not getattr(args, "quiet", False))
    log.info("finished %d iterations in %s; last checkpoint %s", result.iterations, result.work_dir,
             result.checkpoint)
    return 0


def add_test_arguments(p: argparse.ArgumentParser) -> None:
    """``ddeval test CONFIG --data INFOS_DIR --out PRED.json [--checkpoint C] [--split val] [--set k=v ...]``."""
    _add_common(p)
    p.add_argument("--data", default=None, help="folder with <split>.pkl info files (default: data.infos_dir)")
    p.add_argument("--checkpoint", default=None,
                   help="checkpoint file or training work dir (its latest); optional for models without "
                        "parameters (constant velocity, GT oracle)")
    p.add_argument("--out", required=True, help="predictions file to write (JSON)")
    p.add_argument("--split", default=None, help="info split to run on (default: data.test_split, e.g. val)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument("--seeds", type=non_negative_int, nargs="+", default=None, metavar="SEED",
                   help="one run per test seed (train.seed, which seeds every scene): writes OUT's name with "
                        ".seed<SEED> before its extension per seed, e.g. val.seed0.json; score them together with "
                        "`ddeval score --pred val.seed*.json`")


def seed_path(out: str, seed: int) -> str:
    """``work/val.json``, 3 -> ``work/val.seed3.json`` (the predictions file of test seed ``seed``)."""
    stem, ext = os.path.splitext(out)
    return f"{stem}.seed{seed}{ext or '.json'}"


def _seeded(experiment: Any, seed: int) -> Any:
    import dataclasses

    return dataclasses.replace(experiment, train=dataclasses.replace(experiment.train, seed=int(seed)))


def run_test(args: argparse.Namespace) -> int:
    """Load the config (with --set overrides) and write the predictions file; 0 on success."""
    from ddeval.engine.loaders import check_split
    from ddeval.engine.test import run_test as _run

    seeds = list(dict.fromkeys(args.seeds)) if args.seeds else None
    outs = [seed_path(args.out, s) for s in seeds] if seeds else [args.out]
    for out in outs:
        check_output_file(out, "--out", args.overwrite)
    if args.data is not None:
        check_input_folder(args.data, "--data", "pass the folder `ddeval create-data` wrote (it holds <split>.pkl)")
    if args.checkpoint is not None and not os.path.exists(args.checkpoint):
        raise InputError(f"--checkpoint {args.checkpoint}", "a checkpoint file or a training work dir",
                         "nothing there", "pass WORK_DIR/iter_*.pt (or the work dir) from `ddeval train`")
    experiment = _load_experiment(args.config, args.set)
    check_split(experiment.data, args.split or experiment.data.test_split, args.data)
    _set_threads(args)
    for seed, out in zip(seeds or [None], outs):
        summary = _run(experiment if seed is None else _seeded(experiment, seed), out, checkpoint=args.checkpoint,
                       infos_dir=args.data, split=args.split, config_path=args.config, overwrite=args.overwrite,
                       device=args.device, progress=not getattr(args, "quiet", False))
        if "path" in summary:
            print(f"wrote {summary['samples']} predictions ({summary['split']} split"
                  + ("" if seed is None else f", test seed {seed}") + f") to {summary['path']}")
    return 0


def add_cache_features_arguments(p: argparse.ArgumentParser) -> None:
    """``ddeval cache-features CONFIG --checkpoint S1 --data INFOS_DIR --split S --out DIR [--overwrite]``."""
    _add_common(p)
    p.add_argument("--checkpoint", required=True,
                   help="the stage-1 checkpoint file or training work dir (its latest) whose perception is cached")
    p.add_argument("--data", default=None, help="folder with <split>.pkl info files (default: data.infos_dir)")
    p.add_argument("--split", default=None, help="info split to cache (default: data.train_split)")
    p.add_argument("--out", required=True, help="feature cache folder; the split goes to OUT/<split>/ (set "
                   "data.features_dir=OUT to train or test on it)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT/<split>/")


def run_cache_features(args: argparse.Namespace) -> int:
    """Load the config, check the inputs, write the feature cache; 0 on success."""
    import dataclasses

    from ddeval.engine.features import cache_features, check_stage1_checkpoint, check_target
    from ddeval.engine.loaders import infos_path

    check_output_folder(args.out, "--out")
    if args.data is not None:
        check_input_folder(args.data, "--data", "pass the folder `ddeval create-data` wrote (it holds <split>.pkl)")
    check_stage1_checkpoint(args.checkpoint)
    experiment = _load_experiment(args.config, args.set)
    split = args.split or experiment.data.train_split
    if args.data is not None:
        experiment = dataclasses.replace(experiment, data=dataclasses.replace(experiment.data, infos_dir=args.data))
    check_target(args.out, split, args.overwrite)
    infos_path(experiment.data.infos_dir, split)
    _set_threads(args)
    s = cache_features(experiment, args.checkpoint, split, args.out, overwrite=args.overwrite, device=args.device,
                       progress=not getattr(args, "quiet", False))
    print(f"wrote the feature cache of {s['samples']} samples ({split} split) to {s['path']}: {s['bytes']} bytes, "
          f"{s['bytes_per_sample']:.0f} bytes per sample")
    return 0
