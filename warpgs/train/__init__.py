"""Training (``python -m warpgs.train``): the configuration and presets, the loss, the loop, the learning curve."""

from .config import PER_SCENARIO_PRESETS, PRESETS, LossConfig, OptimizerConfig, TrainConfig, config_from_args
from .curves import plot_learning_curve
from .loop import lr_factor, train
from .loss import batch_loss, position_loss

__all__ = ["TrainConfig", "OptimizerConfig", "LossConfig", "PRESETS", "PER_SCENARIO_PRESETS", "config_from_args",
           "train", "batch_loss", "position_loss", "lr_factor", "plot_learning_curve"]
