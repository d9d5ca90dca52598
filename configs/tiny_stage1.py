"""Stage 1 (sparse perception) at CPU scale: ResNet-18, 352 x 128 input, 64-d heads, 60 det / 10 map anchors,
2 decoder layers. Anchors are generated (grid boxes, random lines) unless `model.det_anchors` / `model.map_anchors`
name k-means files (`ddeval kmeans --kind det --k 60`, `--kind map --k 10`)."""
from ddeval.experiment import DataConfig, Experiment, TrainConfig
from ddeval_plugins.sparse_perception.configs import SparsePerceptionConfig

config = Experiment(
    name="tiny_stage1",
    model=SparsePerceptionConfig(
        depth=18, with_cp=False, embed_dims=64, num_groups=4, num_decoder=2,
        num_det_anchors=60, num_det_temp_instances=40, det_encoder_dims=(32, 8, 8, 16), det_learnable_pts=2,
        det_num_output=60, num_map_anchors=10, map_learnable_pts=1, map_fix_height=(0.0,),
    ),
    data=DataConfig(infos_dir="data/infos", loader="images", batch_size=2, input_size=(352, 128),
                    sequences_split_num=2),
    train=TrainConfig(iterations=200, lr=4e-4, weight_decay=1e-3, backbone_lr_mult=0.5, warmup_iters=20,
                      min_lr_ratio=1e-3, grad_clip=25.0, checkpoint_interval=100, log_interval=10,
                      base_batch_size=2),
)
