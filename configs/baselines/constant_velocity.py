"""Constant velocity from the CAN-bus speed (straight ahead); no training."""
from ddeval.experiment import DataConfig, Experiment
from ddeval_plugins.baselines.configs import ConstantVelocityConfig

config = Experiment(name="constant_velocity", model=ConstantVelocityConfig(source="ego_status"),
                    data=DataConfig(infos_dir="data/infos", loader="infos", batch_size=64))
