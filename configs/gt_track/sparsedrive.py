"""GT-perception track (docs/gt_perception.md): SparseDrive's motion planner, planner only, from scratch on the
annotated boxes and polylines: `configs/tiny_stage2_sparsedrive.py` with `on_gt_track` (loader "gt_perception", no
stage-1 run, 1,500 iterations of batch 8, lr 1e-3). Reads data/infos-mini and data/anchors-mini
(docs/gt_perception.md has the commands).

    nice ddeval train configs/gt_track/sparsedrive.py --work-dir work/gt/sparsedrive --threads 1
    ddeval test configs/gt_track/sparsedrive.py --checkpoint work/gt/sparsedrive --out work/gt/sparsedrive.json
"""
import os

from ddeval.config import load_config
from ddeval_plugins.motion_planning.configs import on_gt_track

BASE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tiny_stage2_sparsedrive.py")
config = on_gt_track(load_config(BASE), "gt_sparsedrive", ego_status=False)
