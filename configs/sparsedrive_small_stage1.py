"""SparseDrive-S stage 1 (spec/model.md §1.6): ResNet-50 (ImageNet init), 704 x 256, 900 det (600 temporal) and
100 map anchors from k-means, 6 decoder layers; total batch 64, AdamW lr 4e-4 (backbone x 0.5), weight decay 1e-3,
cosine to 1e-3 lr over 43,900 iterations (100 epochs of 439), 500 warm-up iterations from lr / 3, clip 25, fp16.

Files: `ddeval kmeans --infos data/infos/train.pkl --out data/kmeans` writes the anchors; the backbone weights are
torchvision's `resnet50-19c8e357.pth`. Differences: fp16 autocast covers the whole loss (the reference: backbone,
neck and depth only, static scale 32; here a dynamic GradScaler), see docs/training.md."""
from ddeval.experiment import DataConfig, Experiment, TrainConfig
from ddeval_plugins.sparse_perception.configs import SparsePerceptionConfig

config = Experiment(
    name="sparsedrive_small_stage1",
    model=SparsePerceptionConfig(
        depth=50, pretrained="ckpt/resnet50-19c8e357.pth", with_cp=True, embed_dims=256, num_decoder=6,
        num_det_anchors=900, det_anchors="data/kmeans/kmeans_det_900.npz", num_det_temp_instances=600,
        num_map_anchors=100, map_anchors="data/kmeans/kmeans_map_100.npz", num_map_temp_instances=0,
    ),
    data=DataConfig(infos_dir="data/infos", loader="images", batch_size=64, num_workers=4, input_size=(704, 256),
                    sequences_split_num=2),
    train=TrainConfig(iterations=43900, lr=4e-4, weight_decay=1e-3, backbone_lr_mult=0.5, warmup_iters=500,
                      warmup_ratio=1.0 / 3, min_lr_ratio=1e-3, grad_clip=25.0, amp=True, amp_dtype="float16",
                      seed=0, deterministic=True, checkpoint_interval=4390, log_interval=50,
                      scale_lr_by_batch=True, base_batch_size=64),
)
