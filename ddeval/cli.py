"""The `ddeval` command line: one argparse entry point with a subcommand per job."""
from __future__ import annotations

import argparse
import logging
import os
import sys
import traceback
from typing import Callable, Dict, Optional, Sequence

from ddeval import __version__
from ddeval.errors import DdevalError, one_line, os_error_message

log = logging.getLogger("ddeval")


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (no usage dump) and exit with status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


# Each command lives in its own module, imported only when that command is used (so `ddeval --help` stays fast).
# name: (module, function adding the arguments, function running it, one-line help)
COMMANDS: Dict[str, tuple] = {
    "make-synthetic": ("ddeval.synthetic.generate", "add_arguments", "run",
                       "write a synthetic dataset in the exact nuScenes format (v1.0-mini; v1.0-trainval with "
                       "--preset trainval)"),
    "create-data": ("ddeval.data.convert", "add_arguments", "run",
                    "convert nuScenes into SparseDrive info pickles + a GT cache (npz/JSON) for scoring; info "
                    "pickles can run code when loaded: trusted sources only"),
    "kmeans": ("ddeval.anchors.cli", "add_arguments", "run",
               "cluster plan / motion / det / map anchors from an info pickle (SparseDrive schema)"),
    "train": ("ddeval.engine.cli", "add_train_arguments", "run_train",
              "train a model from a config (iteration based, resumable; torchrun for several processes)"),
    "test": ("ddeval.engine.cli", "add_test_arguments", "run_test",
             "run a model over a split and write a predictions file (JSON)"),
    "cache-features": ("ddeval.engine.cli", "add_cache_features_arguments", "run_cache_features",
                       "run stage 1 once over a split and store what a stage-2 planner consumes (planner-only "
                       "training and testing with data.loader=features)"),
    "score": ("ddeval.eval.score", "add_arguments", "run",
              "L2 / collision tables of a predictions file under every published protocol"),
    "compare": ("ddeval.eval.compare", "add_arguments", "run",
                "one table of several runs (and the published rows), one column group per protocol"),
    "visualize": ("ddeval.viz.command", "add_arguments", "run",
                  "pictures of a predictions file (BEV from the GT cache alone; CAM_FRONT and the six cameras with a "
                  "dataroot; a scene as a video), or the preview of one keyframe of a dataroot"),
    "figures": ("ddeval.viz.figures", "add_arguments", "run",
                "figures of runs: top-1 vs all candidates over a scene, mode diversity D per method, the robustness "
                "curve (L2 / collision against perception noise)"),
    "convert-checkpoint": ("ddeval.engine.convert_checkpoint", "add_arguments", "run",
                           "map a released SparseDrive checkpoint (mmcv .pth) onto a config's model, strictly, and "
                           "write a ddeval weights file"),
    "benchmark": ("ddeval.engine.benchmark", "add_arguments", "run",
                  "latency, FPS and peak memory of a model per module (backbone, FPN, heads, each denoising call, "
                  "decoding, copies) on real or synthetic frames; JSON + Markdown"),
    "demo": ("ddeval.demo", "add_arguments", "run", "the main job on the synthetic dataset (generates it if absent)"),
}


def _entry(name: str, which: int) -> Callable:
    import importlib

    module = importlib.import_module(COMMANDS[name][0])
    return getattr(module, COMMANDS[name][which])


def build_parser(argv: Optional[Sequence[str]] = None) -> argparse.ArgumentParser:
    parser = _Parser(prog="ddeval", description="Open-loop evaluation of end-to-end driving planners on nuScenes.",
                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--version", action="version", version=f"ddeval {__version__}")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                        help="logging level")
    parser.add_argument("--quiet", action="store_true", help="only warnings and errors; no progress bars")
    subs = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    chosen = next((a for a in (argv or []) if a in COMMANDS), None)
    for name, (_, _, _, help_text) in COMMANDS.items():
        sub = subs.add_parser(name, help=help_text, description=help_text,
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        if name == chosen:  # only the command being run imports its module
            _entry(name, 1)(sub)
            sub.set_defaults(_run=_entry(name, 2))
    return parser


def _setup_logging(level: str, quiet: bool) -> None:
    logging.basicConfig(level=logging.WARNING if quiet else getattr(logging, level),
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr, force=True)


def main(argv: Optional[Sequence[str]] = None) -> int:
    # global options may also follow the subcommand
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    quiet = "--quiet" in argv
    argv = [a for a in argv if a != "--quiet"]
    args = parser.parse_args(argv)
    args.quiet = quiet
    if args.command is None:
        parser.print_help()
        return 2
    _setup_logging(args.log_level, args.quiet)
    run: Callable[[argparse.Namespace], int] = args._run
    debug = args.log_level == "DEBUG"
    try:
        return int(run(args))
    except KeyboardInterrupt:
        print(f"ddeval {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `ddeval ... | head`: the reader left; stop quietly, as other command-line tools do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error when Python flushes stdout
        return 141
    except BaseException as exc:  # the last line of defence: one line, a traceback only with DEBUG
        return _report(args.command, exc, debug)


def _report(command: str, exc: BaseException, debug: bool) -> int:
    """Print the one-line message of a failed command (and its traceback with DEBUG); returns the exit status.

    DdevalError (the user's input, raised where it is read) and OSError on a path (an unreadable, missing or
    wrong-kind file the checks did not catch) exit 2; anything else is a bug in ddeval and exits 1.
    """
    if isinstance(exc, SystemExit):
        raise exc
    if debug:
        traceback.print_exception(type(exc), exc, exc.__traceback__, file=sys.stderr)
    if isinstance(exc, DdevalError):
        print(f"ddeval {command}: error: {one_line(str(exc))}", file=sys.stderr)
        return exc.exit_code
    if isinstance(exc, OSError) and exc.filename is not None:
        print(f"ddeval {command}: error: {os_error_message(exc)}", file=sys.stderr)
        return 2
    print(f"ddeval {command}: internal error (a bug, please report it with --log-level DEBUG output): "
          f"{type(exc).__name__}: {one_line(str(exc))}", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
