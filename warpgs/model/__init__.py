"""The dynamics model: PointConv layers, the object-centric U-Net, pose fitting."""

from .config import ModelConfig
from .dynamics import DynamicsModel, bundled_checkpoints, membership, resolve_checkpoint, rollout

__all__ = ["DynamicsModel", "ModelConfig", "bundled_checkpoints", "membership", "resolve_checkpoint", "rollout"]
