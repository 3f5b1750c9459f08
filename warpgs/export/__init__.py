"""Export of rollouts: USD stages (splats, object transforms, cameras) and per-frame .ply."""

from .ply import export_ply_frames
from .rollout import Rollout
from .usd import export_usd, read_usd

__all__ = ["Rollout", "export_ply_frames", "export_usd", "read_usd"]
