"""The GT future as the plan: the floor of every metric (its collisions are the logged drive's)."""
from ddeval.experiment import DataConfig, Experiment
from ddeval_plugins.baselines.configs import GTOracleConfig

config = Experiment(name="gt_oracle", model=GTOracleConfig(),
                    data=DataConfig(infos_dir="data/infos", loader="infos", batch_size=64))
