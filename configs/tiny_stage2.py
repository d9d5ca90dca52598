"""SparseDrive stage 2 at CPU scale: the tiny stage-1 model (ResNet-18, 352 x 128, 64-d) plus the motion planner
(3 interaction layers, queue 4; 6 agent / 6 ego modes). Anchors are generated unless `model.motion_anchors` /
`model.plan_anchors` (and the stage-1 ones) name `ddeval kmeans` files."""
from ddeval.experiment import DataConfig, Experiment, TrainConfig
from ddeval_plugins.motion_planning.configs import SparseDriveConfig

config = Experiment(
    name="tiny_stage2",
    model=SparseDriveConfig(
        depth=18, with_cp=False, embed_dims=64, num_groups=4, num_decoder=2,
        num_det_anchors=60, num_det_temp_instances=40, det_encoder_dims=(32, 8, 8, 16), det_learnable_pts=2,
        det_num_output=60, num_map_anchors=10, num_map_temp_instances=3, map_learnable_pts=1,
        map_fix_height=(0.0,), num_det=20, num_map=5, ego_feature_map_scale=(4, 11),
    ),
    data=DataConfig(infos_dir="data/infos", loader="images", batch_size=2, input_size=(352, 128),
                    sequences_split_num=2),
    train=TrainConfig(iterations=200, lr=3e-4, weight_decay=1e-3, backbone_lr_mult=0.1, warmup_iters=20,
                      min_lr_ratio=1e-3, grad_clip=25.0, checkpoint_interval=100, log_interval=10,
                      base_batch_size=2),
)
