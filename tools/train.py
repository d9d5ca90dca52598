"""`python tools/train.py CONFIG [--work-dir W] [--cfg-options K=V ...] [--seed S]`: `ddeval train`, SparseDrive's
spelling (its default work dir work_dirs/<config name>; several processes: tools/dist_train.sh)."""
from __future__ import annotations

from typing import NoReturn, Optional, Sequence

import _wrap


def main(argv: Optional[Sequence[str]] = None) -> NoReturn:
    p = _wrap.parser("tools/train.py", "train", "train a model from a config")
    p.add_argument("config", help="Python config file (configs/)")
    p.add_argument("--work-dir", default=None, help="checkpoints and logs (default: work_dirs/<config name>)")
    p.add_argument("--seed", type=int, default=None, help="training seed (the config's train.seed)")
    _wrap.add_config_options(p)
    args, rest = _wrap.parse(p, argv)
    work_dir = args.work_dir or f"work_dirs/{_wrap.config_name(args.config)}"
    seed = [] if args.seed is None else [f"train.seed={args.seed}"]
    _wrap.run(["train", args.config, "--work-dir", work_dir, *_wrap.set_options(args.cfg_options + seed), *rest])


if __name__ == "__main__":
    main()
