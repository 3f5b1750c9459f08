"""The embedded default datasets: small fixed-seed simulated scenes, built on first use into a cache folder.

``DEFAULT_SPEC`` is the training data and its own test split (newton's XPBD, scenes drawn from
``variation.VARIED``); ``CROSS_SPEC`` is the cross-simulator test split (MuJoCo's engine, another
rig, density and contact parameters: ``variation.CROSS``), which tells whether a model learned
collisions or our simulator.
"""

from __future__ import annotations

import os
from pathlib import Path

from .variation import CROSS, VARIED

__all__ = ["DEFAULT_SPEC", "CROSS_SPEC", "default_dataset_root", "cross_dataset_root"]

# Benchmark specs (warpgs.data.generate.BENCHMARKS has the paper-sized ones), sized for README's first
# command on 2 CPU cores: about 100 Gaussians an object keep a training step cheap, and 6 test scenes per
# scenario tell the methods apart. 24 training scenes a scenario, each seen a few times, teach more than
# 8 seen often in the same steps (bowling: whether a ball rolls on through the pins varies with masses no
# view shows). Version a name whenever its spec or the generator's output changes.
DEFAULT_SPEC = {"name": "default-v7", "seed": 0, "rig": "table4", "width": 160, "height": 120, "num_frames": 20,
                "gaussians_per_object": 100, "clean": False, "compress": False, "variation": VARIED.to_dict(),
                "scenes": {"bowling": {"train": 24, "test": 6}, "cube_stacks": {"train": 24, "test": 6}}}
CROSS_SPEC = {"name": "default-cross-v2", "seed": 1, "rig": "cross3", "width": 160, "height": 120, "num_frames": 20,
              "gaussians_per_object": 150, "clean": False, "compress": False, "variation": CROSS.to_dict(),
              "scenes": {"bowling": {"test": 6}, "cube_stacks": {"test": 6}}}


def _cache(cache: str | os.PathLike | None) -> Path:
    return Path(cache or os.environ.get("WARPGS_CACHE") or Path.home() / ".cache" / "warpgs")


def _built(spec: dict, cache, progress: bool) -> Path:
    from .generate import generate_benchmark  # here: the generator loads newton, which only a build needs

    root = _cache(cache) / spec["name"]
    # Several processes may ask at once (a study's runs, torchrun's ranks): they wait for the one building.
    generate_benchmark(root, spec, workers=max(1, min(4, os.cpu_count() or 1)), progress=progress, wait=True)
    return root


def default_dataset_root(cache: str | os.PathLike | None = None, progress: bool = True) -> Path:
    """Root of the embedded default dataset under ``$WARPGS_CACHE`` or ~/.cache/warpgs, generated if
    missing (one process per core, at most 4)."""
    return _built(DEFAULT_SPEC, cache, progress)


def cross_dataset_root(cache: str | os.PathLike | None = None, progress: bool = True) -> Path:
    """Root of the cross-simulator test split, beside the default dataset, generated if missing."""
    return _built(CROSS_SPEC, cache, progress)
