"""GT-perception track (docs/gt_perception.md): DiffusionDrive (truncated diffusion, 2-layer cascade, released
schedule), planner only, from scratch on the annotated boxes and polylines: `configs/tiny_stage2_diffusiondrive.py`
with `on_gt_track` (loader "gt_perception", no stage-1 run, 1,500 iterations of batch 8, lr 1e-3). Reads data/infos-
mini and data/anchors-mini (docs/gt_perception.md has the commands).

    nice ddeval train configs/gt_track/diffusiondrive.py --work-dir work/gt/diffusiondrive --threads 1
    ddeval test configs/gt_track/diffusiondrive.py --checkpoint work/gt/diffusiondrive --out work/gt/diffusiondrive.json
"""
import os

from ddeval.config import load_config
from ddeval_plugins.motion_planning.configs import on_gt_track

BASE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tiny_stage2_diffusiondrive.py")
config = on_gt_track(load_config(BASE), "gt_diffusiondrive", ego_status=False)
