"""SparseDrive stage 2 at CPU scale on the synthetic mini set, started from `configs/tiny_stage1_mini.py`: the same
perception (its model fields, read from that file, so the stage-1 weights load), the map head's 3 temporal
instances, and the motion planner (3 interaction layers, queue 4, 6 agent / 6 ego modes) with k-means motion and
plan anchors (`ddeval kmeans --kind all`). Joint training as in the reference (spec/model.md §2.8): the
perception losses are kept, the backbone's lr at x0.1, warm-up and cosine; but lr 1e-3 (the reference's 3e-4 is
for 5,860 iterations of 48 samples; this run has 200 of 2). `model.init_from` names the stage-1 work dir (its
latest checkpoint; only `motion_plan_head.*` is new). Pass stage 1's `--set` values again.

    nice ddeval train configs/tiny_stage2_sparsedrive.py --work-dir work/s2 --threads 1
    ddeval test configs/tiny_stage2_sparsedrive.py --checkpoint work/s2 --out work/s2/val.json
    ddeval score --pred work/s2/val.json --gt data/infos-mini --protocol all
"""
import dataclasses
import os

from ddeval.config import load_config
from ddeval.experiment import Experiment, TrainConfig
from ddeval_plugins.motion_planning.configs import SparseDriveConfig
from ddeval_plugins.sparse_perception.configs import SparsePerceptionConfig

STAGE1 = load_config(os.path.join(os.path.dirname(os.path.abspath(__file__)), "tiny_stage1_mini.py"))
PERCEPTION = {f.name: getattr(STAGE1.model, f.name) for f in dataclasses.fields(SparsePerceptionConfig)}
ANCHORS = os.path.dirname(STAGE1.model.det_anchors)

config = Experiment(
    name="tiny_stage2_sparsedrive",
    model=SparseDriveConfig(
        **dict(PERCEPTION, num_map_temp_instances=3),
        motion_anchors=f"{ANCHORS}/kmeans_motion_6.npz", plan_anchors=f"{ANCHORS}/kmeans_plan_6.npz",
        num_det=50, num_map=10, ego_feature_map_scale=(4, 11), init_from="work/s1",
    ),
    data=STAGE1.data,
    train=TrainConfig(iterations=200, lr=1e-3, weight_decay=1e-3, backbone_lr_mult=0.1, warmup_iters=20,
                      min_lr_ratio=1e-3, grad_clip=25.0, checkpoint_interval=100, log_interval=10,
                      base_batch_size=2),
)
