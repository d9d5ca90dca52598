"""`python tools/cache_features.py CONFIG CHECKPOINT --out DIR [--data INFOS_DIR] [--split S] [--cfg-options K=V ...]`:
`ddeval cache-features` (CHECKPOINT positional, as in tools/test.py: the stage-1 file or work dir whose perception
is run once over the split; the planner then trains on DIR with `--cfg-options data.loader=features
data.features_dir=DIR`)."""
from __future__ import annotations

from typing import NoReturn, Optional, Sequence

import _wrap


def main(argv: Optional[Sequence[str]] = None) -> NoReturn:
    p = _wrap.parser("tools/cache_features.py", "cache-features",
                     "run stage 1 once over a split and store what the stage-2 planner consumes")
    p.add_argument("config", help="Python config file of the stage-2 model (configs/)")
    p.add_argument("checkpoint", help="stage-1 checkpoint file or training work dir (its latest)")
    p.add_argument("--out", required=True, help="feature cache folder (the split goes to OUT/<split>/)")
    _wrap.add_config_options(p)
    args, rest = _wrap.parse(p, argv)
    _wrap.run(["cache-features", args.config, "--checkpoint", args.checkpoint, "--out", args.out,
               *_wrap.set_options(args.cfg_options), *rest])


if __name__ == "__main__":
    main()
