"""Data: the paper's scene layout (reader and writer), raw recordings, the simulated dataset generator and the
embedded default dataset; ``load_npz`` (the restricted unpickler, :mod:`warpgs.formats.npzfile`) is re-exported."""

from ..formats.npzfile import load_npz
from .default import cross_dataset_root, default_dataset_root
from .layout import SceneFiles, colour_key
from .scene import Sample, Scene, SceneDataset, scene_folders

__all__ = ["cross_dataset_root", "default_dataset_root", "Sample", "Scene", "SceneDataset", "SceneFiles", "colour_key",
           "load_npz", "scene_folders"]
