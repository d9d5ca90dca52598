"""`python tools/test.py CONFIG CHECKPOINT [--out PRED.json] [--eval] [--cfg-options K=V ...]`: `ddeval test`,
SparseDrive's spelling (CHECKPOINT positional: a file or a work dir; with --eval the predictions are then scored by
`ddeval score` against --data's GT cache)."""
from __future__ import annotations

import os
import sys
from typing import NoReturn, Optional, Sequence

import _wrap


def main(argv: Optional[Sequence[str]] = None) -> NoReturn:
    p = _wrap.parser("tools/test.py", "test", "run a model over a split and write its predictions file")
    p.add_argument("config", help="Python config file (configs/)")
    p.add_argument("checkpoint", nargs="?", default=None,
                   help="checkpoint file or training work dir (its latest); omit it for models without parameters")
    p.add_argument("--out", default=None,
                   help="predictions file, JSON (default: work_dirs/<config name>/predictions.json)")
    p.add_argument("--data", default=None, help="folder with <split>.pkl infos and gt_cache/ (default: the config's)")
    p.add_argument("--eval", nargs="*", default=None, metavar="METRIC",
                   help="then score the predictions (`ddeval score --gt DATA`; needs --data); metric names such as "
                        "SparseDrive's 'bbox' are accepted: every part the predictions carry is scored")
    _wrap.add_config_options(p)
    args, rest = _wrap.parse(p, argv)
    if args.eval is not None and args.data is None:
        p.error("--eval scores against a GT cache: pass --data DIR (the `create-data` output)")
    out = args.out or os.path.join("work_dirs", _wrap.config_name(args.config), "predictions.json")
    test = ["test", args.config, "--out", out, *_wrap.set_options(args.cfg_options), *rest]
    test += ["--checkpoint", args.checkpoint] if args.checkpoint else []
    test += ["--data", args.data] if args.data else []
    status = _wrap.call(test)
    if status != 0 or args.eval is None:
        sys.exit(status)
    _wrap.run(["score", "--pred", out, "--gt", args.data])


if __name__ == "__main__":
    main()
