"""The embedded default datasets: small fixed-seed simulated scenes, built on first use into a cache folder.

``DEFAULT_SPEC`` is the training data and its own test split (newton's XPBD, scenes drawn from
``variation.VARIED``); ``CROSS_SPEC`` is the cross-simulator test split (MuJoCo's engine, another
rig, density and contact parameters: ``variation.CROSS``), which tells whether a model learned
collisions or our simulator.
"""

from __future__ import annotations

import os
from pathlib import Path

from .generate import generate_benchmark
from .variation import CROSS, VARIED

__all__ = ["DEFAULT_SPEC", "MEDIUM_SPEC", "EMBEDDED_SPECS", "CROSS_SPEC", "default_dataset_root", "cross_dataset_root"]

# Benchmark specs (warpgs.data.generate.BENCHMARKS has the paper-sized ones), sized for README's first
# command on 2 CPU cores: about 100 Gaussians an object keep a training step cheap, and 6 test scenes per
# scenario tell the methods apart. Version a name whenever its spec or the generator's output changes.
DEFAULT_SPEC = {"name": "default-v6", "seed": 0, "rig": "table4", "width": 160, "height": 120, "num_frames": 20,
                "gaussians_per_object": 100, "clean": False, "compress": False, "variation": VARIED.to_dict(),
                "scenes": {"bowling": {"train": 8, "test": 6}, "cube_stacks": {"train": 8, "test": 6}}}
# The medium CPU preset's data: the same distribution, three times the training scenes (the first 8 of
# each scenario and the 6 test scenes are default-v6's own: same seeds, same settings).
MEDIUM_SPEC = {**DEFAULT_SPEC, "name": "medium-v1",
               "scenes": {"bowling": {"train": 24, "test": 6}, "cube_stacks": {"train": 24, "test": 6}}}
EMBEDDED_SPECS = {"default": DEFAULT_SPEC, "medium": MEDIUM_SPEC}
CROSS_SPEC = {"name": "default-cross-v2", "seed": 1, "rig": "cross3", "width": 160, "height": 120, "num_frames": 20,
              "gaussians_per_object": 150, "clean": False, "compress": False, "variation": CROSS.to_dict(),
              "scenes": {"bowling": {"test": 6}, "cube_stacks": {"test": 6}}}


def _cache(cache: str | os.PathLike | None) -> Path:
    return Path(cache or os.environ.get("WARPGS_CACHE") or Path.home() / ".cache" / "warpgs")


def _built(spec: dict, cache, progress: bool) -> Path:
    root = _cache(cache) / spec["name"]
    # Several processes may ask at once (a study's runs, torchrun's ranks): they wait for the one building.
    generate_benchmark(root, spec, workers=max(1, min(4, os.cpu_count() or 1)), progress=progress, wait=True)
    return root


def default_dataset_root(cache: str | os.PathLike | None = None, progress: bool = True,
                         name: str = "default") -> Path:
    """Root of an embedded dataset (``EMBEDDED_SPECS[name]``: "default" or "medium") under ``$WARPGS_CACHE``
    or ~/.cache/warpgs, generated if missing (one process per core, at most 4)."""
    if name not in EMBEDDED_SPECS:
        raise ValueError(f"embedded_data: expected one of {sorted(EMBEDDED_SPECS)}, got {name!r}")
    return _built(EMBEDDED_SPECS[name], cache, progress)


def cross_dataset_root(cache: str | os.PathLike | None = None, progress: bool = True) -> Path:
    """Root of the cross-simulator test split, beside the default dataset, generated if missing."""
    return _built(CROSS_SPEC, cache, progress)
