"""ModelConfig: every choice of the dynamics network, serialisable with checkpoints."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from ..kernels.neighbors import KNN_MAX_K
from ..utils.checks import check_int
from .priors import PRIORS
from .registry import NETWORKS

__all__ = ["ModelConfig"]

BLOCKS = ("conv_norm", "bottleneck")
POOLINGS = ("object_mean", "random_point")
ID_SIMILARITIES = ("dot", "cosine")
NORMALISERS = ("mask_sum", "mask_sum_plus_one")
RIGID_FIT_IDS = ("membership", "argmax")


def _int_tuple(name: str, value, length: int | None) -> tuple[int, ...]:
    """``value`` as a tuple of ints >= 1 (of ``length`` where given); an int is repeated ``length``
    times (once without a length)."""
    if isinstance(value, int) and not isinstance(value, bool):
        return (check_int(name, value),) * (length or 1)
    try:
        values = tuple(value)
    except TypeError:
        raise ValueError(f"{name}: expected an int or a sequence of ints, got {value!r}") from None
    if not values or (length is not None and len(values) != length):
        count = "one or more" if length is None else str(length)
        raise ValueError(f"{name}: expected {count} ints >= 1, got {value!r}")
    return tuple(check_int(f"{name}[{i}]", v) for i, v in enumerate(values))


@dataclass(kw_only=True)
class ModelConfig:
    """Dynamics-model configuration.

    The defaults are warpgs's CPU-sized model; :meth:`paper` gives the capacity and layers of
    the authors' released code (docs/architecture.md, "Model options: where each value comes
    from", says which value comes from where).

    Attributes:
        architecture: the network, a name in ``warpgs.model.networks.NETWORKS``: "warpgs" (the
            paper's object-centric U-Net on the dense Gaussians) or "gs_dynamics" (the GS-Dynamics*
            baseline, warpgs.model.networks.gs_dynamics; its settings in ``gs_dynamics``, a dict of
            GSDynamicsConfig fields).
        parameterisation: "velocity" (x_{t+1} = x_t + v) or "acceleration" (x_{t+1} = x_t + v_t + a).
        prior: the step the network corrects (warpgs.model.priors): "none" (the paper's: the output
            is the motion, decoded by ``parameterisation``), "still" (x_t + correction) or
            "ballistic" (constant velocity + gravity, each object lifted onto the table, +
            correction) or "rigid" (each object's last rigid motion repeated, + gravity, lifted,
            + correction); with a prior the correction starts at zero and ``parameterisation``
            must be "velocity".
        prior_friction: the coefficient mu of Coulomb friction at the table that the "ballistic" and
            "rigid" priors add (warpgs.model.priors.table_friction): an object whose lowest Gaussian
            is within 1.5 cm of the table loses mu g a frame of its contact slip, none of it when it
            rolls. 0 (the default): no friction, a prior that slows nothing.
        contact_slip: each point's inputs also hold its object's slip at the table
            (warpgs.model.priors.contact_slip: the velocity of the body's point at the table below
            its centre over the last frame, from the rigid fit t-1 -> t): near zero for a rolling
            ball, its sliding speed for a ball pushed without spin. Not in the paper, whose inputs
            are the velocities and heights alone; without it a model cannot tell a ball that will
            slow (sliding) from one that rolls on.
        object_centric: Object / Relational PointConv split by object IDs; False = one conv
            over all neighbours, every Gaussian one object (the ablation), which also
            disables pose fitting.
        pose_fitting: per-object rigid fit (Kabsch) of the predicted motion gives positions
            and rotations; False = positions as predicted, rotations from a 6D head.
        k: neighbours per convolution at the dense, 2 cm and 5 cm levels (an int: the same k
            at every level); a conv takes the k of its query level.
        c_mid: kernel-MLP output width (Cmid of eq. 11).
        kernel_hidden: hidden widths of the kernel MLP h (an int: one hidden layer).
        block: "conv_norm" (PointConv, LayerNorm, GELU; residual relational refinement; skips
            added after a decoder block) or "bottleneck" (the released residual bottleneck
            blocks: unary in -> out/4 with BatchNorm, a BatchNorm kernel MLP with ReLU, a
            positional encoding beside the features of same-level and downsampling object
            convs, LeakyReLU 0.2, a max-pool shortcut across levels, decoder skips through a
            Linear + BatchNorm inside the upsampling conv; the input MLP gets BatchNorm and
            LeakyReLU 0.2, the head LeakyReLU).
        head_hidden: hidden widths of the prediction head (dense features -> outputs).
        pooling: how a voxel level is made from the finer one: "object_mean" (the mean of each
            (scene, object, cell)) or "random_point" (one point of each (scene, cell), objects
            mixed: a random one in training mode, the one nearest the cell's mean in eval mode).
        id_similarity: the object mask's similarity of two ID vectors: "dot" (w_i . w_0) or
            "cosine" (w_i . w_0 / (|w_i| |w_0|)).
        normaliser: what a conv's masked sum is divided by: "mask_sum" (max(sum_k m, eps)) or
            "mask_sum_plus_one" (sum_k m + 1).
        isolated_relational_shortcut: a relational conv at a point with at most one neighbour
            in reach (itself) gives its shortcut only, not the activated conv + shortcut.
        rigid_fit_ids: IDs of the per-object rigid fit with soft IDs: "membership" (every
            Gaussian enters every object's fit with its membership as weight) or "argmax" (each
            Gaussian enters its most likely object's fit only, as with hard IDs).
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
    prior: str = "none"
    prior_friction: float = 0.0
    contact_slip: bool = False
    object_centric: bool = True
    pose_fitting: bool = True
    k: tuple[int, int, int] = (16, 16, 16)
    c_mid: int = 4
    kernel_hidden: tuple[int, ...] = (16,)
    widths: tuple[int, int, int] = (32, 64, 128)
    voxel_sizes: tuple[float, float] = (0.02, 0.05)
    radii: tuple[float, float, float] = (0.03, 0.06, 0.15)
    velocity_scale: float = 0.01
    height_scale: float = 0.1
    block: str = "conv_norm"
    head_hidden: tuple[int, ...] = (32,)
    pooling: str = "object_mean"
    id_similarity: str = "dot"
    normaliser: str = "mask_sum"
    isolated_relational_shortcut: bool = False
    rigid_fit_ids: str = "membership"
    gs_dynamics: dict = field(default_factory=dict)  # GSDynamicsConfig fields (architecture="gs_dynamics")
    extra: dict = field(default_factory=dict)  # free-form notes kept with checkpoints

    def __post_init__(self) -> None:
        if self.architecture not in NETWORKS:
            raise ValueError(f"architecture: expected one of {sorted(NETWORKS)}, got {self.architecture!r}")
        if self.parameterisation not in ("velocity", "acceleration"):
            raise ValueError(f"parameterisation: expected 'velocity' or 'acceleration', got {self.parameterisation!r}")
        if self.prior not in PRIORS:
            raise ValueError(f"prior: expected one of {PRIORS}, got {self.prior!r}")
        if not isinstance(self.prior_friction, (int, float)) or isinstance(self.prior_friction, bool) \
                or not 0 <= self.prior_friction <= 2:
            raise ValueError(f"prior_friction: expected a friction coefficient in [0, 2], got {self.prior_friction!r}")
        if self.prior_friction > 0 and self.prior not in ("ballistic", "rigid"):
            raise ValueError(f"prior_friction: friction acts in the 'ballistic' and 'rigid' priors, not in "
                             f"prior={self.prior!r}")
        if self.prior != "none" and self.parameterisation != "velocity":
            raise ValueError(f"prior: {self.prior!r} is corrected by the network's output, which needs "
                             f"parameterisation 'velocity', got {self.parameterisation!r}")
        for name, choices in (("block", BLOCKS), ("pooling", POOLINGS), ("id_similarity", ID_SIMILARITIES),
                              ("normaliser", NORMALISERS), ("rigid_fit_ids", RIGID_FIT_IDS)):
            if getattr(self, name) not in choices:
                raise ValueError(f"{name}: expected one of {choices}, got {getattr(self, name)!r}")
        self.c_mid = check_int("c_mid", self.c_mid)
        if not isinstance(self.isolated_relational_shortcut, bool):
            raise ValueError(f"isolated_relational_shortcut: expected a bool, "
                             f"got {self.isolated_relational_shortcut!r}")
        self.k = _int_tuple("k", self.k, 3)
        self.kernel_hidden = _int_tuple("kernel_hidden", self.kernel_hidden, None)
        self.head_hidden = _int_tuple("head_hidden", self.head_hidden, None)
        if max(self.k) > KNN_MAX_K:
            raise ValueError(f"k: at most {KNN_MAX_K} neighbours (warpgs.ops.knn's limit), got {self.k}")
        self.widths = tuple(int(w) for w in self.widths)
        self.voxel_sizes = tuple(float(v) for v in self.voxel_sizes)
        self.radii = tuple(float(r) for r in self.radii)
        if len(self.widths) != 3 or min(self.widths) < 1:
            raise ValueError(f"widths: expected three positive ints, got {self.widths}")
        if self.block == "bottleneck" and min(self.widths) < 4:
            raise ValueError(f"widths: bottleneck blocks narrow to a quarter of the width, so need widths >= 4, "
                             f"got {self.widths}")
        if len(self.voxel_sizes) != 2 or not 0 < self.voxel_sizes[0] < self.voxel_sizes[1]:
            raise ValueError(f"voxel_sizes: expected two increasing sizes > 0, got {self.voxel_sizes}")
        if len(self.radii) != 3 or min(self.radii) <= 0:
            raise ValueError(f"radii: expected three radii > 0, got {self.radii}")
        if self.velocity_scale <= 0 or self.height_scale <= 0:
            raise ValueError("velocity_scale, height_scale: expected > 0")
        if not self.object_centric:
            self.pose_fitting = False

    @classmethod
    def paper(cls, **overrides) -> "ModelConfig":
        """The capacity and layers of the authors' released code (``overrides``: other fields).

        Its 0.15 m neighbour cutoff is the search radius of every level: a kNN within a radius
        keeps exactly the neighbours an unbounded kNN keeps unmasked by that distance cutoff.
        """
        released = dict(k=(32, 16, 8), kernel_hidden=(8, 8), radii=(0.15, 0.15, 0.15), block="bottleneck",
                        head_hidden=(256, 256, 256), pooling="random_point", id_similarity="cosine",
                        normaliser="mask_sum_plus_one", isolated_relational_shortcut=True, rigid_fit_ids="argmax")
        return cls(**{**released, **overrides})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        """The config :meth:`to_dict` wrote. Fields a checkpoint lacks (it predates them) take the
        value of the model it was saved from: its head's one hidden layer was as wide as the
        dense level; every other field's default is that model's choice."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"config: unknown ModelConfig fields {sorted(unknown)}")
        if "head_hidden" not in d:
            d = {**d, "head_hidden": (d.get("widths", cls.widths)[0],)}
        return cls(**d)
