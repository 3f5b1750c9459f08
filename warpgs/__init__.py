"""warpgs: learned multi-object collision dynamics on 3D Gaussians, in NVIDIA Warp.

The whole public API is re-exported here.
"""

from . import arrays, data, ops
from .cameras import Cameras
from .export import Rollout, export_ply_frames, export_usd, read_usd
from .gaussians import Gaussians
from .model import DynamicsModel, ModelConfig, rollout
from .render import RenderOutput, assign_object_ids, render, rendering_contributions
from .step import State, step

__version__ = "0.1.0"

__all__ = ["Cameras", "DynamicsModel", "Gaussians", "ModelConfig", "RenderOutput", "Rollout", "State", "arrays",
           "assign_object_ids", "data", "export_ply_frames", "export_usd", "ops", "read_usd", "render",
           "rendering_contributions", "rollout", "step", "__version__"]
