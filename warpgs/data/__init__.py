"""Data: the paper's scene layout (reader and writer), the restricted unpickler, the simulated dataset generator."""

from ..formats.npzfile import load_npz
from .default import default_dataset_root
from .layout import SceneFiles, colour_key
from .scene import Sample, Scene, SceneDataset

__all__ = ["default_dataset_root", "Sample", "Scene", "SceneDataset", "SceneFiles", "colour_key", "load_npz"]
