"""`python tools/compare.py A/metrics.json B/metrics.json [--published] [--protocol P] [--format md]`:
`ddeval compare` (the same options)."""
from __future__ import annotations

import sys

import _wrap

if __name__ == "__main__":
    _wrap.run(["compare", *sys.argv[1:]])
