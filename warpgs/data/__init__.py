"""Data: the paper's scene layout (reader), the restricted unpickler, the simulated dataset generator."""

from .safe_pickle import load_npz
from .scene import Sample, Scene, SceneDataset, colour_key

__all__ = ["Sample", "Scene", "SceneDataset", "colour_key", "load_npz"]
