"""AD-MLP-style ego-status MLP (ego status + command + 1 s of ego history); trains in about a minute on CPU."""
from ddeval.experiment import DataConfig, Experiment, TrainConfig
from ddeval_plugins.baselines.configs import EgoMLPConfig

config = Experiment(
    name="ego_mlp",
    model=EgoMLPConfig(hidden=256, layers=3, use_history=True),
    data=DataConfig(infos_dir="data/infos", loader="infos", batch_size=32),
    train=TrainConfig(iterations=2000, lr=1e-3, weight_decay=1e-4, warmup_iters=50, grad_clip=10.0,
                      checkpoint_interval=500, log_interval=50, base_batch_size=32),
)
