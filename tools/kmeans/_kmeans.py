"""Shared by tools/kmeans/kmeans_<kind>.py: SparseDrive's k-means scripts (which take no arguments: infos from
data/infos, anchors as data/kmeans/kmeans_<kind>_<K>.npy) as `ddeval kmeans --kind <kind> --npy`."""
from __future__ import annotations

import os
import sys
from typing import NoReturn, Optional, Sequence

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # tools/, for _wrap

import _wrap  # noqa: E402


def main(kind: str, argv: Optional[Sequence[str]] = None) -> NoReturn:
    """``ddeval kmeans --kind KIND --infos INFOS --out OUT --npy [other options]``."""
    p = _wrap.parser(f"tools/kmeans/kmeans_{kind}.py", "kmeans",
                     f"cluster the {kind} anchors (the .npz with its settings, SparseDrive's .npy and a picture)")
    p.add_argument("--infos", "--ann-file", default="data/infos/train.pkl",
                   help="train info pickle written by create_data (trusted files only: pickles can run code)")
    p.add_argument("--out", default="data/kmeans", help="anchor folder (SparseDrive's data/kmeans)")
    args, rest = _wrap.parse(p, argv)
    _wrap.run(["kmeans", "--kind", kind, "--infos", args.infos, "--out", args.out, "--npy", *rest])
