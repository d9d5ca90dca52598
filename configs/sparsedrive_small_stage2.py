"""SparseDrive-S stage 2 (spec/model.md §2.8): stage 1's model and recipe (`configs/sparsedrive_small_stage1.py`)
plus the motion planner, trained jointly with the perception losses kept: total batch 48 (8 GPUs x 6), 5,860
iterations (10 epochs of 586), AdamW lr 3e-4 with the backbone at x0.1, weight decay 1e-3, 500 warm-up iterations
from lr / 3, cosine to 1e-3 lr, clip 25, fp16; 33 temporal map instances; motion (10, 6, 12, 2) and plan
(3, 6, 6, 2) anchors from k-means. `model.init_from` is the stage-1 work dir (its latest checkpoint; the
reference's `load_from`): the perception weights load strictly, only `motion_plan_head.*` is new.

    ddeval kmeans --infos data/infos/train.pkl --kind all --out data/kmeans
    torchrun --nproc_per_node 8 -m ddeval train configs/sparsedrive_small_stage1.py --work-dir work/stage1
    torchrun --nproc_per_node 8 -m ddeval train configs/sparsedrive_small_stage2.py --work-dir work/stage2
    torchrun --nproc_per_node 8 -m ddeval test configs/sparsedrive_small_stage2.py --checkpoint work/stage2 \\
        --out work/stage2/val.json
"""
import dataclasses
import os

from ddeval.config import load_config
from ddeval.experiment import Experiment
from ddeval_plugins.motion_planning.configs import SparseDriveConfig
from ddeval_plugins.sparse_perception.configs import SparsePerceptionConfig

STAGE1 = load_config(os.path.join(os.path.dirname(os.path.abspath(__file__)), "sparsedrive_small_stage1.py"))
PERCEPTION = {f.name: getattr(STAGE1.model, f.name) for f in dataclasses.fields(SparsePerceptionConfig)}

config = Experiment(
    name="sparsedrive_small_stage2",
    model=SparseDriveConfig(
        **dict(PERCEPTION, num_map_temp_instances=33),
        motion_anchors="data/kmeans/kmeans_motion_6.npz", plan_anchors="data/kmeans/kmeans_plan_6.npz",
        init_from="work/stage1",
    ),
    data=dataclasses.replace(STAGE1.data, batch_size=48),
    train=dataclasses.replace(STAGE1.train, iterations=5860, lr=3e-4, backbone_lr_mult=0.1, base_batch_size=48,
                              checkpoint_interval=586),
)
