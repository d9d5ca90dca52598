"""`python tools/visualize.py --dataroot D [--version v1.0-mini] [--scene NAME] [--sample-index K] --out DIR`:
`ddeval visualize` (DIR/cameras.png: the six cameras with their boxes; DIR/bev.png: the map, boxes and ego drive
around keyframe K of the scene), the pictures `ddeval demo` draws."""
from __future__ import annotations

import sys

import _wrap

if __name__ == "__main__":
    _wrap.run(["visualize", *sys.argv[1:]])
