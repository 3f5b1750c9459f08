"""Torch-facing point operations over the Warp kernels in ``warpgs.kernels``."""

from .neighbors import *  # noqa: F403
from .neighbors import __all__  # noqa: F401
