"""The dynamics model: PointConv layers, the object-centric U-Net, pose fitting."""

from .config import ModelConfig
from .dynamics import (
    ROLLOUT_BOUND_M,
    DynamicsModel,
    RolloutDiverged,
    bundled_checkpoints,
    membership,
    resolve_checkpoint,
    rollout,
)

__all__ = ["DynamicsModel", "ModelConfig", "ROLLOUT_BOUND_M", "RolloutDiverged", "bundled_checkpoints", "membership",
           "resolve_checkpoint", "rollout"]
