"""The tiny stage-1 model set up to overfit one scene on CPU (the "learning works" check of docs/training.md):
no GridMask, no image augmentation or photometric distortion (training sees the test-time preprocessing), k-means
det anchors clustered on the scene itself, a longer schedule at a higher lr.

    ddeval make-synthetic --preset tiny --out data/synthetic-tiny
    ddeval create-data --dataroot data/synthetic-tiny --version v1.0-mini --out data/infos-tiny
    ddeval kmeans --infos data/infos-tiny/train.pkl --kind det --k 100 --out data/anchors-tiny
    ddeval train configs/tiny_stage1_overfit.py --work-dir work/overfit
    ddeval test configs/tiny_stage1_overfit.py --checkpoint work/overfit --split train --out work/overfit/train.json
    ddeval score --pred work/overfit/train.json --gt data/infos-tiny --split train
"""
from ddeval.data.dataset import DatasetConfig
from ddeval.experiment import DataConfig, Experiment, TrainConfig
from ddeval_plugins.sparse_perception.configs import SparsePerceptionConfig

INPUT_WH = (352, 128)
TEST_RESIZE = 352 / 1600  # the test-time factor for 1600 x 900 cameras (ddeval.data.transforms.AugRanges)

config = Experiment(
    name="tiny_stage1_overfit",
    model=SparsePerceptionConfig(
        depth=18, with_cp=False, embed_dims=64, num_groups=4, num_decoder=2,
        num_det_anchors=100, det_anchors="data/anchors-tiny/kmeans_det_100.npz", num_det_temp_instances=60,
        det_encoder_dims=(32, 8, 8, 16), det_learnable_pts=2, det_num_output=100,
        num_map_anchors=10, map_learnable_pts=1, map_fix_height=(0.0,), grid_mask_prob=0.0,
    ),
    data=DataConfig(infos_dir="data/infos-tiny", loader="images", batch_size=2, input_size=INPUT_WH,
                    sequences_split_num=2,
                    dataset=DatasetConfig(input_wh=INPUT_WH, resize_lim=(TEST_RESIZE, TEST_RESIZE), rot_lim=(0.0, 0.0),
                                          rand_flip=False, photometric=False)),
    train=TrainConfig(iterations=600, lr=1e-3, weight_decay=1e-3, backbone_lr_mult=1.0, warmup_iters=20,
                      min_lr_ratio=1e-2, grad_clip=25.0, checkpoint_interval=100, log_interval=10,
                      base_batch_size=2),
)
