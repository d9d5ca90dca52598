"""GT-perception track (docs/gt_perception.md): truncated diffusion with a single decoder layer, planner only, from
scratch on the annotated boxes and polylines: `configs/tiny_stage2_diffusiondrive_single.py` with `on_gt_track`
(loader "gt_perception", no stage-1 run, 1,500 iterations of batch 8, lr 1e-3). Reads data/infos-mini and
data/anchors-mini (docs/gt_perception.md has the commands).

    nice ddeval train configs/gt_track/single_layer.py --work-dir work/gt/single_layer --threads 1
    ddeval test configs/gt_track/single_layer.py --checkpoint work/gt/single_layer --out work/gt/single_layer.json
"""
import os

from ddeval.config import load_config
from ddeval_plugins.motion_planning.configs import on_gt_track

BASE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tiny_stage2_diffusiondrive_single.py")
config = on_gt_track(load_config(BASE), "gt_single_layer", ego_status=False)
