"""Multi-view recordings -> training data (``python -m warpgs.prepare``): the pipeline is in
:mod:`warpgs.prepare.pipeline`, the command in ``__main__.py``."""

from .pipeline import PrepareConfig, associate_masks, prepare_scene

__all__ = ["PrepareConfig", "prepare_scene", "associate_masks"]
