"""Shared by the tools/ scripts: parse the reference (SparseDrive / mmdet3d) spelling and run one `ddeval` command.

The scripts hold no logic of their own: each maps its arguments onto ``ddeval.cli.main([...])`` (the function the
``ddeval`` console script runs) and exits with its status. Options a script does not name are passed on unchanged.
"""
from __future__ import annotations

import argparse
import os
import sys
from typing import Iterable, List, NoReturn, Optional, Sequence, Tuple

#: mmcv's launchers; ddeval needs none (it reads torchrun's environment), so they are accepted and not passed on.
LAUNCHERS = ("none", "pytorch", "slurm", "mpi")


def parser(prog: str, command: str, description: str) -> argparse.ArgumentParser:
    """An ArgumentParser whose help ends by naming the ddeval command that the other options go to."""
    return argparse.ArgumentParser(
        prog=prog, description=f"{description} (runs `ddeval {command}`)",
        epilog=f"Any other option is passed to `ddeval {command}` unchanged (see `ddeval {command} --help`).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter, allow_abbrev=False)


def add_config_options(p: argparse.ArgumentParser) -> None:
    """SparseDrive's --cfg-options / --options (mapped to --set), --launcher and --local_rank (accepted, unused)."""
    p.add_argument("--cfg-options", "--options", nargs="+", default=[], metavar="KEY=VALUE",
                   help="override config fields, e.g. train.lr=3e-4 (ddeval's --set)")
    p.add_argument("--launcher", choices=LAUNCHERS, default="none",
                   help="accepted for SparseDrive's scripts; ddeval reads torchrun's environment itself")
    p.add_argument("--local_rank", "--local-rank", type=int, default=0, help=argparse.SUPPRESS)


def set_options(pairs: Iterable[str]) -> List[str]:
    """``["a=1", "b=2"]`` -> ``["--set", "a=1", "--set", "b=2"]``."""
    return [x for pair in pairs for x in ("--set", pair)]


def parse(p: argparse.ArgumentParser, argv: Optional[Sequence[str]]) -> Tuple[argparse.Namespace, List[str]]:
    """Known options and the rest (passed on to the ddeval command)."""
    return p.parse_known_args(sys.argv[1:] if argv is None else list(argv))


def config_name(config: str) -> str:
    """``configs/baselines/ego_mlp.py`` -> ``ego_mlp`` (SparseDrive's default work dir is work_dirs/<this>)."""
    return os.path.splitext(os.path.basename(config))[0]


def call(argv: Sequence[str]) -> int:
    """Run ``ddeval ARGV`` in this process; its exit status."""
    from ddeval.cli import main

    return main(list(argv))


def run(argv: Sequence[str]) -> NoReturn:
    """Run ``ddeval ARGV`` in this process and exit with its status."""
    sys.exit(call(argv))
