"""warpgs: learned multi-object collision dynamics on 3D Gaussians, in NVIDIA Warp.

The whole public API is re-exported here.
"""

from .cameras import Cameras
from . import ops
from .gaussians import Gaussians

__version__ = "0.1.0"

__all__ = ["Cameras", "Gaussians", "ops", "__version__"]
