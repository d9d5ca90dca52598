"""`python tools/convert_checkpoint.py IN.pth --config CONFIG --out OUT.pt [--from sparsedrive] [--overwrite]`:
`ddeval convert-checkpoint` (a released SparseDrive checkpoint mapped strictly onto the config's model; `--from`
defaults to sparsedrive here)."""
from __future__ import annotations

from typing import NoReturn, Optional, Sequence

import _wrap


def main(argv: Optional[Sequence[str]] = None) -> NoReturn:
    p = _wrap.parser("tools/convert_checkpoint.py", "convert-checkpoint",
                     "convert a released SparseDrive checkpoint into a ddeval weights file")
    p.add_argument("checkpoint", help="the released checkpoint (.pth, mmcv layout)")
    p.add_argument("--from", dest="source", default="sparsedrive", help="the code base that wrote it")
    args, rest = _wrap.parse(p, argv)
    _wrap.run(["convert-checkpoint", args.checkpoint, "--from", args.source, *rest])


if __name__ == "__main__":
    main()
