"""`python tools/create_data.py nuscenes --root-path ./data/nuscenes --out-dir ./data/infos --version v1.0-mini`:
`ddeval create-data` in the spelling of SparseDrive's / mmdet3d's converter (info pickles + the GT cache)."""
from __future__ import annotations

import os
from typing import NoReturn, Optional, Sequence

import _wrap

#: mmdet3d's version names -> ddeval's ('v1.0' is trainval there).
VERSIONS = {"v1.0": "v1.0-trainval", "v1.0-trainval": "v1.0-trainval", "v1.0-mini": "v1.0-mini"}


def main(argv: Optional[Sequence[str]] = None) -> NoReturn:
    p = _wrap.parser("tools/create_data.py", "create-data", "convert nuScenes into info pickles and a GT cache")
    p.add_argument("dataset", nargs="?", default="nuscenes", choices=["nuscenes"], help="dataset kind")
    p.add_argument("--root-path", default="./data/nuscenes", help="nuScenes dataroot (ddeval's --dataroot)")
    p.add_argument("--out-dir", default="./data/infos", help="output folder: train.pkl, val.pkl, gt_cache/")
    p.add_argument("--version", default="v1.0-trainval", choices=sorted(VERSIONS), help="dataset version")
    p.add_argument("--canbus", default=None, help="folder holding can_bus/: must be the root path (ddeval reads "
                                                  "ROOT/can_bus)")
    p.add_argument("--extra-tag", default="nuscenes", help="accepted; ddeval's files are train.pkl / val.pkl")
    p.add_argument("--max-sweeps", type=int, default=10, choices=[10],
                   help="lidar sweeps per info: ddeval's infos keep SparseDrive's 10")
    args, rest = _wrap.parse(p, argv)
    if args.canbus is not None and os.path.abspath(args.canbus) != os.path.abspath(args.root_path):
        p.error(f"--canbus {args.canbus}: ddeval reads the CAN bus from {args.root_path}/can_bus; move or link "
                f"can_bus/ there")
    _wrap.run(["create-data", "--dataroot", args.root_path, "--version", VERSIONS[args.version],
               "--out", args.out_dir, *rest])


if __name__ == "__main__":
    main()
