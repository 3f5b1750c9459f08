"""The dynamics model: PointConv layers, the object-centric U-Net, pose fitting."""

from .config import ModelConfig
from .dynamics import DynamicsModel, membership, rollout

__all__ = ["DynamicsModel", "ModelConfig", "membership", "rollout"]
