"""Data shipped with warpgs: camera rigs, object meshes, presets (read with importlib.resources)."""
