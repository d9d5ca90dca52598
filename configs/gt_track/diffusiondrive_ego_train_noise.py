"""`configs/gt_track/diffusiondrive_ego.py` trained under perception noise (a regulariser against memorising the 323
train frames through their exact boxes; docs/gt_perception.md): box positions 0.5 m, velocities 0.5 m/s, 10 % of
the boxes missed, map points 0.2 m. Test it on clean perception by zeroing the noise at test time:

    nice ddeval train configs/gt_track/diffusiondrive_ego_train_noise.py --work-dir work/gt/dd_ego_noise --threads 1
    ddeval test configs/gt_track/diffusiondrive_ego_train_noise.py --checkpoint work/gt/dd_ego_noise \\
        --out work/gt/dd_ego_noise.json --set data.perception_noise.position_m=0 \\
        --set data.perception_noise.velocity_mps=0 --set data.perception_noise.miss_rate=0 \\
        --set data.perception_noise.map_point_m=0
"""
import dataclasses
import os

from ddeval.config import load_config
from ddeval.data.perception_noise import PerceptionNoise

BASE = load_config(os.path.join(os.path.dirname(os.path.abspath(__file__)), "diffusiondrive_ego.py"))
NOISE = PerceptionNoise(position_m=0.5, velocity_mps=0.5, miss_rate=0.1, map_point_m=0.2)
config = dataclasses.replace(BASE, name="gt_diffusiondrive_ego_train_noise",
                             data=dataclasses.replace(BASE.data, perception_noise=NOISE))
