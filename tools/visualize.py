"""`python tools/visualize.py --dataroot D [--version v1.0-mini] [--scene NAME] [--sample-index K] --out DIR`: the
preview pictures of :mod:`ddeval.viz.preview` (DIR/cameras.png: the six cameras with their boxes; DIR/bev.png: the
map, boxes and ego drive around keyframe K of the scene), as `ddeval demo` draws them."""
from __future__ import annotations

import argparse
import os
import sys
from typing import Optional, Sequence


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="tools/visualize.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--dataroot", required=True, help="nuScenes folder (real or `ddeval make-synthetic`'s)")
    p.add_argument("--version", default="v1.0-mini", help="dataset version")
    p.add_argument("--scene", default=None, help="scene name, e.g. scene-0061 (default: the first scene)")
    p.add_argument("--sample-index", type=int, default=0, help="keyframe of the scene (0 = first)")
    p.add_argument("--out", required=True, help="folder for cameras.png and bev.png")
    args = p.parse_args(argv)
    if not os.path.isdir(os.path.join(args.dataroot, args.version)):
        p.error(f"--dataroot {args.dataroot}: no {args.version}/ tables there (pass the nuScenes folder and --version)")
    from nuscenes.nuscenes import NuScenes

    from ddeval.viz.preview import _nth_sample, bev_preview, camera_mosaic

    nusc = NuScenes(version=args.version, dataroot=args.dataroot, verbose=False)
    scenes = {s["name"]: s for s in nusc.scene}
    if args.scene is not None and args.scene not in scenes:
        p.error(f"--scene {args.scene}: not in {args.dataroot}; its scenes: {sorted(scenes)}")
    scene = scenes[args.scene] if args.scene else nusc.scene[0]
    os.makedirs(args.out, exist_ok=True)
    print(camera_mosaic(nusc, _nth_sample(nusc, scene, args.sample_index), os.path.join(args.out, "cameras.png")))
    print(bev_preview(nusc, scene["token"], os.path.join(args.out, "bev.png"), sample_index=args.sample_index))
    return 0


if __name__ == "__main__":
    sys.exit(main())
