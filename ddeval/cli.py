"""The `ddeval` command line: one argparse entry point with a subcommand per job."""
from __future__ import annotations

import argparse
import logging
import sys
from typing import Callable, Dict, List, Optional, Sequence

from ddeval import __version__
from ddeval.errors import DdevalError

log = logging.getLogger("ddeval")


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (no usage dump) and exit with status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


# --------------------------------------------------------------------------------------------------- make-synthetic
def _add_make_synthetic(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="folder to write the dataset to (a nuScenes dataroot)")
    p.add_argument("--preset", choices=["mini", "tiny"], default="mini",
                   help="mini: the 10 v1.0-mini scenes, ~40 keyframes each; tiny: 2 short scenes for tests")
    p.add_argument("--seed", type=_int, default=0, help="world seed; the same seed gives the same files")
    p.add_argument("--image-size", nargs=2, type=_positive_int, metavar=("W", "H"), default=[1600, 900],
                   help="camera image size in pixels (intrinsics are scaled to it)")
    p.add_argument("--workers", type=_positive_int, default=2, help="processes, one scene each")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")


def _run_make_synthetic(args: argparse.Namespace) -> int:
    from ddeval.data.synthetic.generate import make_synthetic
    from ddeval.data.summary import format_summary

    summary = make_synthetic(args.out, args.preset, args.seed, tuple(args.image_size), args.overwrite,
                             args.workers, progress=not args.quiet)
    print(format_summary(summary))
    return 0


# ------------------------------------------------------------------------------------------------------------ demo
def _add_demo(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", default="data/synthetic-mini", help="dataset folder; generated there if absent")
    p.add_argument("--preset", choices=["mini", "tiny"], default="mini", help="preset used when generating")
    p.add_argument("--out", default="work/demo", help="folder for the demo's pictures and reports")
    p.add_argument("--seed", type=_int, default=0, help="world seed when generating")
    p.add_argument("--workers", type=_positive_int, default=2, help="processes when generating")


def _run_demo(args: argparse.Namespace) -> int:
    from ddeval.demo import run_demo

    return run_demo(args.data, args.preset, args.out, args.seed, args.workers, progress=not args.quiet)


def _add_kmeans(p: argparse.ArgumentParser) -> None:
    from ddeval.anchors.cli import add_arguments

    add_arguments(p)


def _run_kmeans(args: argparse.Namespace) -> int:
    from ddeval.anchors.cli import run

    return run(args)


Command = Dict[str, object]
COMMANDS: List[Command] = [
    {"name": "make-synthetic", "help": "write a synthetic dataset in the exact nuScenes v1.0-mini format",
     "add": _add_make_synthetic, "run": _run_make_synthetic},
    {"name": "demo", "help": "the main job on the synthetic dataset (generates it if absent)",
     "add": _add_demo, "run": _run_demo},
    {"name": "kmeans", "help": "cluster plan / motion / det / map anchors from an info pickle (SparseDrive schema)",
     "add": _add_kmeans, "run": _run_kmeans},
]


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="ddeval", description="Open-loop evaluation of end-to-end driving planners on nuScenes.",
                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--version", action="version", version=f"ddeval {__version__}")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                        help="logging level")
    parser.add_argument("--quiet", action="store_true", help="only warnings and errors; no progress bars")
    subs = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for cmd in COMMANDS:
        sub = subs.add_parser(cmd["name"], help=cmd["help"], description=cmd["help"],
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        cmd["add"](sub)  # type: ignore[operator]
        sub.set_defaults(_run=cmd["run"])
    return parser


def _setup_logging(level: str, quiet: bool) -> None:
    logging.basicConfig(level=logging.WARNING if quiet else getattr(logging, level),
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr, force=True)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = build_parser()
    # global options may also follow the subcommand
    argv = list(sys.argv[1:] if argv is None else argv)
    quiet = "--quiet" in argv
    argv = [a for a in argv if a != "--quiet"]
    args = parser.parse_args(argv)
    args.quiet = quiet
    if args.command is None:
        parser.print_help()
        return 2
    _setup_logging(args.log_level, args.quiet)
    run: Callable[[argparse.Namespace], int] = args._run
    try:
        return int(run(args))
    except DdevalError as exc:
        print(f"ddeval {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"ddeval {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
