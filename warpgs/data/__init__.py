"""Data: the paper's scene layout (reader), the restricted unpickler, the simulated dataset generator."""

from ..npzfile import load_npz
from .default import default_dataset_root
from .scene import Sample, Scene, SceneDataset, colour_key

__all__ = ["default_dataset_root", "Sample", "Scene", "SceneDataset", "colour_key", "load_npz"]
