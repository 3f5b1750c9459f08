"""Per-frame standard 3DGS .ply export of a rollout, for splat viewers."""

from __future__ import annotations

import os
from pathlib import Path

from tqdm import tqdm

from .rollout import Rollout

__all__ = ["export_ply_frames"]


def export_ply_frames(rollout: Rollout, out_dir: str | os.PathLike, progress: bool = False) -> list[Path]:
    """Write ``out_dir/frame_0000.ply`` ... one 3DGS .ply per frame (each atomically); returns the paths."""
    if not isinstance(rollout, Rollout):
        raise TypeError(f"rollout: expected a warpgs.Rollout, got {type(rollout).__name__}")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"out_dir: {str(out_dir)!r} exists and is not a folder")
    paths = []
    for t in tqdm(range(rollout.num_frames), desc=f"ply {rollout.name}", disable=not progress):
        path = out_dir / f"frame_{t:04d}.ply"
        rollout.frame(t).detach().save(path)
        paths.append(path)
    return paths
