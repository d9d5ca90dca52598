"""Stage 1 (sparse perception) at CPU scale on the synthetic mini set (`mini_train`, 323 keyframes): the tiny
model of `configs/tiny_stage1.py` (ResNet-18 from scratch, 352 x 128, 64-d heads, 2 decoder layers) with k-means
anchors of the mini train split (100 det, 20 map), no GridMask, lr 1e-3, 300 iterations of batch 2. Its
checkpoints are what `configs/tiny_stage2_sparsedrive.py` starts from (docs/stage2.md has the whole two-stage run):

    ddeval make-synthetic --out data/synthetic-mini
    ddeval create-data --dataroot data/synthetic-mini --version v1.0-mini --out data/infos-mini
    ddeval kmeans --infos data/infos-mini/train.pkl --kind all --out data/anchors-mini
    ddeval kmeans --infos data/infos-mini/train.pkl --kind det --k 100 --out data/anchors-mini
    ddeval kmeans --infos data/infos-mini/train.pkl --kind map --k 20 --out data/anchors-mini
    nice ddeval train configs/tiny_stage1_mini.py --work-dir work/s1 --threads 1
"""
from ddeval.experiment import DataConfig, Experiment, TrainConfig
from ddeval_plugins.sparse_perception.configs import SparsePerceptionConfig

INFOS = "data/infos-mini"
ANCHORS = "data/anchors-mini"

#: The model settings stage 2 must repeat (same names and shapes, so its weights load into the planner).
MODEL = dict(
    depth=18, with_cp=False, embed_dims=64, num_groups=4, num_decoder=2,
    num_det_anchors=100, det_anchors=f"{ANCHORS}/kmeans_det_100.npz", num_det_temp_instances=60,
    det_encoder_dims=(32, 8, 8, 16), det_learnable_pts=2, det_num_output=100,
    num_map_anchors=20, map_anchors=f"{ANCHORS}/kmeans_map_20.npz", map_learnable_pts=1, map_fix_height=(0.0,),
    grid_mask_prob=0.0,
)

config = Experiment(
    name="tiny_stage1_mini",
    model=SparsePerceptionConfig(**MODEL),
    data=DataConfig(infos_dir=INFOS, train_split="train", test_split="val", loader="images", batch_size=2,
                    input_size=(352, 128), sequences_split_num=2),
    train=TrainConfig(iterations=300, lr=1e-3, weight_decay=1e-3, backbone_lr_mult=0.5, warmup_iters=30,
                      min_lr_ratio=1e-2, grad_clip=25.0, checkpoint_interval=150, log_interval=10,
                      base_batch_size=2),
)
