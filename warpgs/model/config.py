"""ModelConfig: every choice of the dynamics network, serialisable with checkpoints."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from ..kernels.neighbors import KNN_MAX_K

__all__ = ["ModelConfig"]


@dataclass(kw_only=True)
class ModelConfig:
    """Dynamics-model configuration (defaults: the paper's main model, ARCHITECTURE.md).

    Attributes:
        architecture: "warpgs" (the paper's object-centric U-Net on the dense Gaussians) or
            "gs_dynamics" (the GS-Dynamics* baseline, warpgs.baselines.gs_dynamics; its settings in
            ``gs_dynamics``, a dict of GSDynamicsConfig fields).
        parameterisation: "velocity" (x_{t+1} = x_t + v) or "acceleration" (x_{t+1} = x_t + v_t + a).
        object_centric: Object / Relational PointConv split by object IDs; False = one conv
            over all neighbours, every Gaussian one object (the ablation), which also
            disables pose fitting.
        pose_fitting: per-object rigid fit (Kabsch) of the predicted motion gives positions
            and rotations; False = positions as predicted, rotations from a 6D head.
        k: neighbours per convolution.
        c_mid: kernel-MLP output width (Cmid of eq. 11).
        kernel_hidden: hidden width of the kernel MLP h.
        widths: feature widths of the dense, 2 cm and 5 cm levels.
        voxel_sizes: [m] grid sizes of the two pooled levels.
        radii: [m] neighbour-search radius at the dense, 2 cm and 5 cm levels; a
            cross-level conv uses the coarser level's radius.
        velocity_scale: [m / frame] velocities (and predicted velocities / accelerations)
            are divided by this before entering the network.
        height_scale: [m] heights z are divided by this.
    """

    architecture: str = "warpgs"
    parameterisation: str = "velocity"
    object_centric: bool = True
    pose_fitting: bool = True
    k: int = 16
    c_mid: int = 4
    kernel_hidden: int = 16
    widths: tuple[int, int, int] = (32, 64, 128)
    voxel_sizes: tuple[float, float] = (0.02, 0.05)
    radii: tuple[float, float, float] = (0.03, 0.06, 0.15)
    velocity_scale: float = 0.01
    height_scale: float = 0.1
    gs_dynamics: dict = field(default_factory=dict)  # GSDynamicsConfig fields (architecture="gs_dynamics")
    extra: dict = field(default_factory=dict)  # free-form notes kept with checkpoints

    def __post_init__(self) -> None:
        if self.architecture not in ("warpgs", "gs_dynamics"):
            raise ValueError(f"architecture: expected 'warpgs' or 'gs_dynamics', got {self.architecture!r}")
        if self.parameterisation not in ("velocity", "acceleration"):
            raise ValueError(f"parameterisation: expected 'velocity' or 'acceleration', got {self.parameterisation!r}")
        for name in ("k", "c_mid", "kernel_hidden"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected an int >= 1, got {v!r}")
        if self.k > KNN_MAX_K:
            raise ValueError(f"k: at most {KNN_MAX_K} neighbours (warpgs.ops.knn's limit), got {self.k}")
        self.widths = tuple(int(w) for w in self.widths)
        self.voxel_sizes = tuple(float(v) for v in self.voxel_sizes)
        self.radii = tuple(float(r) for r in self.radii)
        if len(self.widths) != 3 or min(self.widths) < 1:
            raise ValueError(f"widths: expected three positive ints, got {self.widths}")
        if len(self.voxel_sizes) != 2 or not 0 < self.voxel_sizes[0] < self.voxel_sizes[1]:
            raise ValueError(f"voxel_sizes: expected two increasing sizes > 0, got {self.voxel_sizes}")
        if len(self.radii) != 3 or min(self.radii) <= 0:
            raise ValueError(f"radii: expected three radii > 0, got {self.radii}")
        if self.velocity_scale <= 0 or self.height_scale <= 0:
            raise ValueError("velocity_scale, height_scale: expected > 0")
        if not self.object_centric:
            self.pose_fitting = False

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"config: unknown ModelConfig fields {sorted(unknown)}")
        return cls(**d)
