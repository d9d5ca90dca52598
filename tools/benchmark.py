"""`python tools/benchmark.py CONFIG [CHECKPOINT] [--samples N] [--cfg-options K=V ...] [...]`: `ddeval benchmark`
(per-module latency, FPS and peak memory) in the spelling of SparseDrive's `tools/benchmark.py`: CHECKPOINT
positional, `--samples` = timed iterations (an integer, unlike the reference's string), `--cfg-options` = --set.
Every other option goes to `ddeval benchmark` unchanged (see `ddeval benchmark --help`)."""
from __future__ import annotations

from typing import NoReturn, Optional, Sequence

import _wrap
from ddeval.argtypes import positive_int


def main(argv: Optional[Sequence[str]] = None) -> NoReturn:
    p = _wrap.parser("tools/benchmark.py", "benchmark", "time a model per module and print its table")
    p.add_argument("config", help="Python config file (configs/)")
    p.add_argument("checkpoint", nargs="?", default=None,
                   help="checkpoint file or training work dir (default: the config's fresh initialisation)")
    p.add_argument("--samples", type=positive_int, default=None,
                   help="timed iterations (ddeval's --iters; warm-up iterations are extra and never timed)")
    _wrap.add_config_options(p)
    args, rest = _wrap.parse(p, argv)
    command = ["benchmark", args.config, *_wrap.set_options(args.cfg_options), *rest]
    command += ["--checkpoint", args.checkpoint] if args.checkpoint else []
    command += ["--iters", str(args.samples)] if args.samples else []
    _wrap.run(command)


if __name__ == "__main__":
    main()
