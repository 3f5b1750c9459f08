"""The embedded default dataset: small fixed-seed simulated scenes, built on first use into a cache folder."""

from __future__ import annotations

import os
from pathlib import Path

from .generate import generate_dataset

__all__ = ["DEFAULT_SPEC", "default_dataset_root"]

# Version the folder name whenever the spec or the generator's output changes.
DEFAULT_SPEC = {"name": "default-v3", "seed": 0, "width": 160, "height": 120, "num_frames": 20,
                "gaussians_per_object": 300, "scenes": {"train": 4, "test": 2},
                "scenarios": ("bowling", "cube_stacks")}


def default_dataset_root(cache: str | os.PathLike | None = None, progress: bool = True) -> Path:
    """Root of the default dataset (``$WARPGS_CACHE`` or ~/.cache/warpgs), generated if missing."""
    base = Path(cache or os.environ.get("WARPGS_CACHE") or Path.home() / ".cache" / "warpgs")
    root = base / DEFAULT_SPEC["name"]
    for scenario in DEFAULT_SPEC["scenarios"]:
        for split, count in DEFAULT_SPEC["scenes"].items():
            generate_dataset(root, scenario, split, count, seed=DEFAULT_SPEC["seed"], width=DEFAULT_SPEC["width"],
                             height=DEFAULT_SPEC["height"], num_frames=DEFAULT_SPEC["num_frames"],
                             gaussians_per_object=DEFAULT_SPEC["gaussians_per_object"], progress=progress)
    return root
