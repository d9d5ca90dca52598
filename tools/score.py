"""`python tools/score.py --pred PRED.json --gt INFOS_DIR [--protocol all] [--out DIR]`: `ddeval score` (the same
options)."""
from __future__ import annotations

import sys

import _wrap

if __name__ == "__main__":
    _wrap.run(["score", *sys.argv[1:]])
