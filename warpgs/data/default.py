"""The embedded default dataset: small fixed-seed simulated scenes, built on first use into a cache folder."""

from __future__ import annotations

import os
from pathlib import Path

from .generate import generate_benchmark

__all__ = ["DEFAULT_SPEC", "default_dataset_root"]

# A benchmark spec (warpgs.data.generate.BENCHMARKS has the paper-sized ones), sized for README's first
# command on 2 CPU cores: 100 Gaussians an object keep a training step cheap, and 6 test scenes per
# scenario tell the methods apart. Version the name whenever the spec or the generator's output changes.
DEFAULT_SPEC = {"name": "default-v4", "seed": 0, "rig": "table4", "width": 160, "height": 120, "num_frames": 20,
                "gaussians_per_object": 100, "clean": False, "compress": False,
                "scenes": {"bowling": {"train": 8, "test": 6}, "cube_stacks": {"train": 8, "test": 6}}}


def default_dataset_root(cache: str | os.PathLike | None = None, progress: bool = True) -> Path:
    """Root of the default dataset (``$WARPGS_CACHE`` or ~/.cache/warpgs), generated if missing (one
    process per core, at most 4)."""
    base = Path(cache or os.environ.get("WARPGS_CACHE") or Path.home() / ".cache" / "warpgs")
    root = base / DEFAULT_SPEC["name"]
    generate_benchmark(root, DEFAULT_SPEC, workers=max(1, min(4, os.cpu_count() or 1)), progress=progress)
    return root
