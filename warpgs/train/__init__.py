"""Training (``python -m warpgs.train``); the code is in loop.py, split by the next commit."""

from .loop import (
    PER_SCENARIO_PRESETS,
    PRESETS,
    LossConfig,
    OptimizerConfig,
    TrainConfig,
    batch_loss,
    config_from_args,
    lr_factor,
    plot_learning_curve,
    position_loss,
    train,
)

__all__ = ["TrainConfig", "OptimizerConfig", "LossConfig", "PRESETS", "PER_SCENARIO_PRESETS", "config_from_args",
           "train", "batch_loss", "position_loss", "lr_factor", "plot_learning_curve"]
