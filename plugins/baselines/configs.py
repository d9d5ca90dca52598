"""Config dataclasses of the sensor-free planners; `build()` makes the planner (called by ddeval's engine)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Literal

from ddeval.config import positive
from ddeval_plugins.baselines.planners import ConstantVelocity, EgoMLP, GTOracle


@dataclass(frozen=True)
class ConstantVelocityConfig:
    source: Literal["ego_status", "history"] = "ego_status"
    use_yaw_rate: bool = False
    horizon: int = 6
    dt: float = 0.5

    def validate(self) -> List[str]:
        return positive(self, "horizon", "dt")

    def build(self) -> ConstantVelocity:
        return ConstantVelocity(self.source, self.use_yaw_rate, self.horizon, self.dt)


@dataclass(frozen=True)
class GTOracleConfig:
    horizon: int = 6
    dt: float = 0.5

    def validate(self) -> List[str]:
        return positive(self, "horizon", "dt")

    def build(self) -> GTOracle:
        return GTOracle()


@dataclass(frozen=True)
class EgoMLPConfig:
    hidden: int = 512
    layers: int = 3
    use_history: bool = True
    horizon: int = 6
    dt: float = 0.5

    def validate(self) -> List[str]:
        return positive(self, "hidden", "layers", "horizon", "dt")

    def build(self) -> EgoMLP:
        return EgoMLP(self.hidden, self.layers, self.use_history, self.horizon, self.dt)
