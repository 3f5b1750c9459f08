"""warpgs: learned multi-object collision dynamics on 3D Gaussians, in NVIDIA Warp.

The whole public API is re-exported here.
"""

from . import data
from .core import arrays, ops
from .core.cameras import Cameras
from .core.gaussians import Gaussians
from .core.raster import RenderOutput, assign_object_ids, denoise_object_ids, render, rendering_contributions
from .export import Rollout, export_ply_frames, export_usd, read_usd
from .model import DynamicsModel, ModelConfig, rollout
from .model.step import State, step

__version__ = "0.1.0"

__all__ = ["Cameras", "DynamicsModel", "Gaussians", "ModelConfig", "RenderOutput", "Rollout", "State", "arrays",
           "assign_object_ids", "denoise_object_ids", "data", "export_ply_frames", "export_usd", "ops", "read_usd",
           "render", "rendering_contributions", "rollout", "step", "__version__"]
