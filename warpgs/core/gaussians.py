"""The Gaussians container and its file formats.

A scene is N 3D Gaussians. Several scenes in one batch are packed: their rows
are concatenated and ``offsets`` (B+1,) marks where each scene starts, so
scene ``b`` is rows ``offsets[b]:offsets[b+1]`` (never padded).

Files:
- ``.ply``: the standard 3D Gaussian Splatting layout (x, y, z, nx, ny, nz,
  f_dc_*, f_rest_*, opacity, scale_*, rot_*), readable by common splat viewers;
  hard object ids travel as an extra ``object_id`` property, soft ids as
  ``object_prob_*``.
- ``.npz``: the paper's ``params_coarse.npz`` keys (means3D, unnorm_rotations,
  logit_opacities, log_scales, shs, rgb_colors), each with a leading time axis
  of length 1; ``object_ids`` and ``offsets`` are extra keys when present.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import torch

from ..formats.npzfile import load_npz
from ..formats.plyfile import read_ply, write_ply
from ..utils.atomic import atomic_write
from ..utils.checks import as_tensor, check_offsets, values_trusted
from ..utils.conventions import SH_C0

__all__ = ["Gaussians", "LOG_SCALE_RANGE", "LOGIT_OPACITY_BOUND", "scene_index", "sh_coeffs_for_degree",
           "sh_degree_for_coeffs"]

_SH_COEFFS = {1: 0, 4: 1, 9: 2, 16: 3}  # coefficients per channel -> degree
# Physical bounds a Gaussian's values are checked against (a hostile or broken file, not a fit): a
# standard deviation from 1 micrometre to 10 m (larger than any scene), an opacity logit of at most 100
# in size (past it the Gaussian is fully transparent or opaque to float32's precision).
LOG_SCALE_RANGE = (math.log(1e-6), math.log(10.0))
LOGIT_OPACITY_BOUND = 100.0


def sh_coeffs_for_degree(degree: int) -> int:
    """Number of SH coefficients per colour channel for ``degree`` in 0..3."""
    if degree not in (0, 1, 2, 3):
        raise ValueError(f"sh_degree: expected 0, 1, 2 or 3, got {degree}")
    return (degree + 1) ** 2


def scene_index(offsets: torch.Tensor | None, n: int, device=None, dtype=torch.int64) -> torch.Tensor:
    """Scene of every packed row, (n,) int64 (or int32), from (B+1,) ``offsets`` (all 0 without offsets)."""
    if offsets is None:
        return torch.zeros(n, dtype=dtype, device=device)
    # Row r lies in scene s where s scene ends are <= r (three ops, no host read: it runs on every search).
    rows = torch.arange(n, device=offsets.device)
    return torch.bucketize(rows, offsets[1:], right=True, out_int32=dtype == torch.int32)


def sh_degree_for_coeffs(num_coeffs: int) -> int:
    if num_coeffs not in _SH_COEFFS:
        raise ValueError(f"sh: expected 1, 4, 9 or 16 coefficients per channel (degree 0..3), got {num_coeffs}")
    return _SH_COEFFS[num_coeffs]


class Gaussians:
    """N 3D Gaussians, possibly several packed scenes.

    Fields (torch tensors, one floating dtype and one device for all):
        means: centres [m], (N, 3).
        quats: rotations as unnormalised quaternions **w, x, y, z**, (N, 4).
        log_scales: log of the per-axis standard deviations [log m], (N, 3).
        logit_opacities: opacity before the sigmoid, (N,).
        sh: spherical-harmonic colour coefficients, (N, (d+1)^2, 3), degree d in 0..3.
        object_ids: ``None``; hard ids (N,) int64, object index 0..M-1 (the
            object drawn with label m+1 in label images); or soft ids (N, M)
            float, each row a distribution over the M objects.
        offsets: ``None`` for one scene, else (B+1,) int64 scene boundaries.

    Construction checks shapes, dtypes and devices, and the values (NaN / Inf, zero
    quaternions, ids, offsets) unless inside ``warpgs.utils.checks.trusted_values()``: those
    checks read back from the device, which a hot loop on tensors it made itself can skip.
    """

    _FLOAT_FIELDS = ("means", "quats", "log_scales", "logit_opacities", "sh")

    def __init__(self, means, quats, log_scales, logit_opacities, sh, object_ids=None, offsets=None):
        self.means = as_tensor("means", means)
        self.quats = as_tensor("quats", quats)
        self.log_scales = as_tensor("log_scales", log_scales)
        self.logit_opacities = as_tensor("logit_opacities", logit_opacities)
        self.sh = as_tensor("sh", sh)
        self.object_ids = None if object_ids is None else as_tensor("object_ids", object_ids)
        self.offsets = None if offsets is None else as_tensor("offsets", offsets)
        self._validate()

    # -- validation -----------------------------------------------------------------
    def _validate(self) -> None:
        m = self.means
        if not m.is_floating_point() or m.dtype not in (torch.float32, torch.float64):
            raise TypeError(f"means: expected float32 or float64, got {m.dtype}")
        if m.ndim != 2 or m.shape[1] != 3:
            raise ValueError(f"means: expected shape (N, 3), got {tuple(m.shape)}")
        n = m.shape[0]
        expected = {"quats": (n, 4), "log_scales": (n, 3), "logit_opacities": (n,)}
        for name in self._FLOAT_FIELDS[1:]:
            t = getattr(self, name)
            if t.dtype != m.dtype:
                raise TypeError(f"{name}: expected dtype {m.dtype} (the dtype of means), got {t.dtype}")
            if t.device != m.device:
                raise ValueError(f"{name}: on device {t.device}, expected {m.device} (the device of means)")
            if name == "sh":
                if t.ndim != 3 or t.shape[0] != n or t.shape[2] != 3:
                    raise ValueError(f"sh: expected shape (N={n}, (d+1)^2, 3), got {tuple(t.shape)}")
                sh_degree_for_coeffs(t.shape[1])
            elif tuple(t.shape) != expected[name]:
                raise ValueError(f"{name}: expected shape {expected[name]}, got {tuple(t.shape)}")
        if not values_trusted():
            self._check_values()
        self._validate_object_ids(n)
        self._validate_offsets(n)

    def _check_values(self) -> None:
        """NaN / Inf in any field and zero quaternions, in one host read (each read waits for the device)."""
        fields = [getattr(self, name).detach() for name in self._FLOAT_FIELDS]
        bad = torch.stack([~torch.isfinite(t).all() for t in fields] + [(fields[1].norm(dim=1) == 0).any()]).tolist()
        for name, is_bad in zip(self._FLOAT_FIELDS, bad):
            if is_bad:
                raise ValueError(f"{name}: contains NaN or Inf")
        if bad[-1]:
            raise ValueError("quats: a quaternion has zero norm, it cannot be normalised to a rotation")

    def _check_bounds(self) -> None:
        """Log-scales and opacity logits inside ``LOG_SCALE_RANGE`` / ``LOGIT_OPACITY_BOUND`` (checked on
        reading a file: a fit in progress may pass through odd values, a file must not hold them)."""
        log_scales, logits = self.log_scales.detach(), self.logit_opacities.detach()
        if not len(log_scales):
            return
        lo, hi, top = (float(v) for v in torch.stack([log_scales.min(), log_scales.max(), logits.abs().max()]))
        if lo < LOG_SCALE_RANGE[0] or hi > LOG_SCALE_RANGE[1]:
            raise ValueError(f"log_scales: values in {lo:.3g}..{hi:.3g}, expected log standard deviations [log m] in "
                             f"{LOG_SCALE_RANGE[0]:.3g}..{LOG_SCALE_RANGE[1]:.3g} (1 micrometre to 10 m)")
        if top > LOGIT_OPACITY_BOUND:
            raise ValueError(f"logit_opacities: |logit| up to {top:.3g}, expected at most {LOGIT_OPACITY_BOUND:g} "
                             f"(past it the opacity is 0 or 1 to float32's precision)")

    def _validate_object_ids(self, n: int) -> None:
        ids = self.object_ids
        if ids is None:
            return
        if ids.device != self.means.device:
            raise ValueError(f"object_ids: on device {ids.device}, expected {self.means.device}")
        if ids.ndim == 1:
            if ids.dtype != torch.int64:
                raise TypeError(f"object_ids: hard ids must be int64, got {ids.dtype}")
            if ids.shape[0] != n:
                raise ValueError(f"object_ids: expected shape (N={n},), got {tuple(ids.shape)}")
            if n and not values_trusted() and int(ids.min()) < 0:
                raise ValueError("object_ids: hard ids must be >= 0 (object index 0..M-1)")
        elif ids.ndim == 2:
            if ids.dtype != self.means.dtype:
                raise TypeError(f"object_ids: soft ids must have dtype {self.means.dtype}, got {ids.dtype}")
            if ids.shape[0] != n or ids.shape[1] < 1:
                raise ValueError(f"object_ids: expected soft ids of shape (N={n}, M>=1), got {tuple(ids.shape)}")
            if n and not values_trusted():
                d = ids.detach()
                negative, off_one = torch.stack([~torch.isfinite(d).all() | (d.min() < 0),
                                                 ((d.sum(1) - 1).abs() > 1e-3).any()]).tolist()
                if negative:
                    raise ValueError("object_ids: soft ids must be finite and >= 0")
                if off_one:
                    raise ValueError("object_ids: every row of soft ids must sum to 1")
        else:
            raise ValueError(f"object_ids: expected (N,) hard or (N, M) soft ids, got shape {tuple(ids.shape)}")

    def _validate_offsets(self, n: int) -> None:
        if self.offsets is not None:
            check_offsets("offsets", self.offsets, n, self.means.device)

    def require_nonempty(self) -> "Gaussians":
        """Raise a ``ValueError`` if there are no Gaussians (or a packed scene has none)."""
        if len(self) == 0:
            raise ValueError("gaussians: the scene is empty (N=0)")
        if self.offsets is not None and bool((self.offsets[1:] == self.offsets[:-1]).any()):
            empty = torch.nonzero(self.offsets[1:] == self.offsets[:-1]).flatten().tolist()
            raise ValueError(f"gaussians: packed scenes {empty} are empty")
        return self

    # -- derived quantities -------------------------------------------------------
    def __len__(self) -> int:
        return self.means.shape[0]

    def __repr__(self) -> str:
        ids = "none" if self.object_ids is None else ("soft" if self.object_ids.ndim == 2 else "hard")
        return (f"Gaussians(N={len(self)}, scenes={self.num_scenes}, sh_degree={self.sh_degree}, "
                f"object_ids={ids}, dtype={self.dtype}, device={self.device})")

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def dtype(self) -> torch.dtype:
        return self.means.dtype

    @property
    def sh_degree(self) -> int:
        return sh_degree_for_coeffs(self.sh.shape[1])

    @property
    def num_scenes(self) -> int:
        return 1 if self.offsets is None else self.offsets.shape[0] - 1

    @property
    def num_objects(self) -> int:
        """M: columns of soft ids, or 1 + the largest hard id (0 without ids)."""
        if self.object_ids is None:
            return 0
        if self.object_ids.ndim == 2:
            return self.object_ids.shape[1]
        return int(self.object_ids.max()) + 1 if len(self) else 0

    @property
    def scales(self) -> torch.Tensor:
        """Per-axis standard deviations [m], (N, 3)."""
        return self.log_scales.exp()

    @property
    def opacities(self) -> torch.Tensor:
        """Opacities in (0, 1), (N,)."""
        return torch.sigmoid(self.logit_opacities)

    @property
    def rotations(self) -> torch.Tensor:
        """Unit quaternions w, x, y, z, (N, 4)."""
        return self.quats / self.quats.norm(dim=1, keepdim=True)

    @property
    def scene_offsets(self) -> torch.Tensor:
        """``offsets``, or [0, N] for a single scene, (B+1,) int64."""
        if self.offsets is not None:
            return self.offsets
        return torch.tensor([0, len(self)], dtype=torch.int64, device=self.device)

    def scene_ids(self) -> torch.Tensor:
        """Scene index of every row, (N,) int64."""
        return scene_index(self.offsets, len(self), self.device)

    # -- construction and conversion ---------------------------------------------
    def _fields(self) -> dict:
        return {name: getattr(self, name) for name in (*self._FLOAT_FIELDS, "object_ids", "offsets")}

    def subset(self, keep) -> "Gaussians":
        """The Gaussians selected by ``keep`` (boolean mask (N,) or indices), of one scene."""
        if self.offsets is not None:
            raise ValueError("subset: selects rows of one scene; this container packs several (offsets)")
        keep = as_tensor("keep", keep).to(self.device)
        ids = None if self.object_ids is None else self.object_ids[keep]
        return Gaussians(self.means[keep], self.quats[keep], self.log_scales[keep], self.logit_opacities[keep],
                         self.sh[keep], object_ids=ids)

    def replace(self, **changes) -> "Gaussians":
        """A new container with some fields replaced (validated like a new one)."""
        unknown = set(changes) - set(self._fields())
        if unknown:
            raise TypeError(f"replace: unknown fields {sorted(unknown)}")
        return Gaussians(**{**self._fields(), **changes})

    def to(self, device=None, dtype: torch.dtype | None = None) -> "Gaussians":
        """Move to ``device`` and/or cast the floating fields (and soft ids) to ``dtype``.

        Returns ``self`` when nothing would change (no copy, no re-validation on hot paths like render).
        """
        if (device is None or torch.device(device) == self.device) and (dtype is None or dtype == self.dtype):
            return self
        out = {}
        for name, t in self._fields().items():
            if t is None:
                out[name] = None
            elif t.is_floating_point():
                out[name] = t.to(device=device, dtype=dtype)
            else:
                out[name] = t.to(device=device)
        return Gaussians(**out)

    def detach(self) -> "Gaussians":
        return Gaussians(**{k: None if t is None else t.detach() for k, t in self._fields().items()})

    def clone(self) -> "Gaussians":
        return Gaussians(**{k: None if t is None else t.clone() for k, t in self._fields().items()})

    def scene(self, b: int) -> "Gaussians":
        """Scene ``b`` of a packed batch, as a single-scene container (views of the rows)."""
        if not -self.num_scenes <= b < self.num_scenes:
            raise IndexError(f"scene: index {b} out of range for {self.num_scenes} scenes")
        off = self.scene_offsets.tolist()
        b %= self.num_scenes
        rows = slice(off[b], off[b + 1])
        fields = {k: None if t is None else t[rows] for k, t in self._fields().items() if k != "offsets"}
        return Gaussians(**fields)

    def scenes(self) -> list["Gaussians"]:
        return [self.scene(b) for b in range(self.num_scenes)]

    @classmethod
    def pack(cls, scenes: list["Gaussians"]) -> "Gaussians":
        """Concatenate single scenes into one packed batch with ``offsets``."""
        scenes = list(scenes)
        if not scenes:
            raise ValueError("scenes: expected at least one Gaussians, got an empty list")
        for i, g in enumerate(scenes):
            if not isinstance(g, Gaussians):
                raise TypeError(f"scenes[{i}]: expected Gaussians, got {type(g).__name__}")
            if g.offsets is not None:
                raise ValueError(f"scenes[{i}]: is already packed; unpack it with .scenes() first")
            if g.sh.shape[1] != scenes[0].sh.shape[1]:
                raise ValueError(f"scenes[{i}]: sh degree {g.sh_degree} differs from scenes[0]'s {scenes[0].sh_degree}")
            kind = None if g.object_ids is None else g.object_ids.ndim
            kind0 = None if scenes[0].object_ids is None else scenes[0].object_ids.ndim
            if kind != kind0:
                raise ValueError(f"scenes[{i}]: object_ids kind differs from scenes[0] "
                                 "(all hard, all soft or all none)")
        counts = torch.tensor([len(g) for g in scenes], dtype=torch.int64)
        offsets = torch.cat([torch.zeros(1, dtype=torch.int64), counts.cumsum(0)]).to(scenes[0].device)
        fields = {name: torch.cat([getattr(g, name) for g in scenes]) for name in cls._FLOAT_FIELDS}
        ids = None
        if kind0 == 1:
            ids = torch.cat([g.object_ids for g in scenes])
        elif kind0 == 2:
            # Scenes with fewer objects get zero membership in the others' extra object columns.
            m = max(g.object_ids.shape[1] for g in scenes)
            ids = torch.cat([torch.nn.functional.pad(g.object_ids, (0, m - g.object_ids.shape[1])) for g in scenes])
        return cls(**fields, object_ids=ids, offsets=offsets)

    # -- files --------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | os.PathLike, device=None) -> "Gaussians":
        """Read a ``.ply`` (3DGS) or ``.npz`` (the paper's params_coarse keys); values outside the physical
        bounds (``LOG_SCALE_RANGE``, ``LOGIT_OPACITY_BOUND``) are refused, naming the file."""
        path = Path(path)
        if path.suffix not in (".ply", ".npz"):
            raise ValueError(f"path: {str(path)!r} has unknown suffix, expected .ply or .npz")
        try:
            g = _from_ply(path) if path.suffix == ".ply" else _from_npz(path)
            g._check_bounds()
        except ValueError as e:  # values or shapes out of bounds: say which file
            if str(path) in str(e):
                raise
            raise ValueError(f"{path}: {e}") from e
        return g if device is None else g.to(device)

    def save(self, path: str | os.PathLike) -> None:
        """Write a ``.ply`` (3DGS; one scene) or ``.npz`` (the paper's keys), atomically."""
        path = Path(path)
        if path.suffix == ".ply":
            _to_ply(self, path)
        elif path.suffix == ".npz":
            _to_npz(self, path)
        else:
            raise ValueError(f"path: {str(path)!r} has unknown suffix, expected .ply or .npz")




# -- .ply (standard 3DGS) --------------------------------------------------------------
def _to_ply(g: Gaussians, path: Path) -> None:
    if g.num_scenes > 1:
        raise ValueError(f"gaussians: a .ply holds one scene, this batch has {g.num_scenes}; save g.scene(b) each")
    g = g.detach().to("cpu")
    n, k = g.sh.shape[:2]
    sh = g.sh.numpy()
    cols = {"x": g.means[:, 0], "y": g.means[:, 1], "z": g.means[:, 2]}
    cols = {name: t.numpy() for name, t in cols.items()}
    zeros = np.zeros(n, dtype=sh.dtype)
    cols.update(nx=zeros, ny=zeros, nz=zeros)
    cols.update({f"f_dc_{c}": sh[:, 0, c] for c in range(3)})
    # 3DGS stores the higher bands channel-major: f_rest_{c*(K-1)+j} = sh[:, 1+j, c].
    rest = sh[:, 1:, :].transpose(0, 2, 1).reshape(n, 3 * (k - 1))
    cols.update({f"f_rest_{i}": rest[:, i] for i in range(rest.shape[1])})
    cols["opacity"] = g.logit_opacities.numpy()
    cols.update({f"scale_{i}": g.log_scales[:, i].numpy() for i in range(3)})
    cols.update({f"rot_{i}": g.quats[:, i].numpy() for i in range(4)})
    if g.object_ids is not None:
        if g.object_ids.ndim == 1:
            if n and int(g.object_ids.max()) >= 2**31:
                raise ValueError("object_ids: ids >= 2^31 cannot be stored in .ply")
            cols["object_id"] = g.object_ids.numpy().astype(np.int32)
        else:
            cols.update({f"object_prob_{m}": g.object_ids[:, m].numpy() for m in range(g.object_ids.shape[1])})
    write_ply(path, cols, comments=("written by warpgs (3D Gaussian Splatting layout)",))


def _numbered(cols: dict, prefix: str, path: Path) -> list[np.ndarray]:
    names = [c for c in cols if c.startswith(prefix) and c[len(prefix):].isdigit()]
    idx = sorted(int(c[len(prefix):]) for c in names)
    if idx != list(range(len(idx))):
        raise ValueError(f"{path}: properties {prefix}* are not numbered 0..{len(idx) - 1}: {sorted(names)}")
    return [cols[f"{prefix}{i}"] for i in idx]


def _from_ply(path: Path) -> Gaussians:
    cols = read_ply(path)
    required = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
                "rot_0", "rot_1", "rot_2", "rot_3"]
    missing = [c for c in required if c not in cols]
    if missing:
        raise ValueError(f"{path}: not a 3D Gaussian Splatting .ply, missing properties {missing}")
    dtype = np.float64 if cols["x"].dtype == np.float64 else np.float32

    def stack(names):
        return np.stack([cols[c].astype(dtype) for c in names], axis=1)

    n = cols["x"].shape[0]
    rest = _numbered(cols, "f_rest_", path)
    if len(rest) % 3:
        raise ValueError(f"{path}: {len(rest)} f_rest_* properties, expected a multiple of 3")
    k = 1 + len(rest) // 3
    try:
        sh_degree_for_coeffs(k)
    except ValueError as e:
        raise ValueError(f"{path}: {len(rest)} f_rest_* properties do not match an SH degree 0..3") from e
    sh = np.empty((n, k, 3), dtype=dtype)
    sh[:, 0, :] = stack(["f_dc_0", "f_dc_1", "f_dc_2"])
    if rest:
        sh[:, 1:, :] = np.stack(rest, axis=1).astype(dtype).reshape(n, 3, k - 1).transpose(0, 2, 1)
    object_ids = None
    probs = _numbered(cols, "object_prob_", path)
    if "object_id" in cols:
        object_ids = cols["object_id"].astype(np.int64)
    elif probs:
        object_ids = np.stack(probs, axis=1).astype(dtype)
    try:
        return Gaussians(stack(["x", "y", "z"]), stack([f"rot_{i}" for i in range(4)]),
                         stack([f"scale_{i}" for i in range(3)]), cols["opacity"].astype(dtype), sh, object_ids)
    except (ValueError, TypeError) as e:
        raise ValueError(f"{path}: {e}") from e


# -- .npz (the paper's params_coarse keys) ---------------------------------------------
_NPZ_KEYS = {"means3D": 2, "unnorm_rotations": 2, "log_scales": 2, "logit_opacities": 2, "shs": 3}


def _to_npz(g: Gaussians, path: Path) -> None:
    g = g.detach().to("cpu")
    arrays = {
        "means3D": g.means.numpy()[None],
        "unnorm_rotations": g.quats.numpy()[None],
        "log_scales": g.log_scales.numpy()[None],
        "logit_opacities": g.logit_opacities.numpy()[None, :, None],
        "shs": g.sh.numpy()[None],
        "rgb_colors": np.clip(SH_C0 * g.sh[:, 0, :].numpy() + 0.5, 0.0, 1.0)[None],
    }
    if g.object_ids is not None:
        arrays["object_ids"] = g.object_ids.numpy()
    if g.offsets is not None:
        arrays["offsets"] = g.offsets.numpy()
    with atomic_write(path) as tmp:
        np.savez(tmp, **arrays)


def _from_npz(path: Path) -> Gaussians:
    arrays = load_npz(path)
    objects = [k for k, a in arrays.items() if not isinstance(a, np.ndarray) or a.dtype.hasobject]
    if objects:
        raise ValueError(f"{path}: keys {objects} hold pickled objects; params_coarse.npz holds plain arrays")
    if "shs" not in arrays and "rgb_colors" in arrays:
        # Colour-only files: degree-0 SH whose DC term reproduces rgb_colors.
        arrays["shs"] = ((arrays["rgb_colors"].astype(np.float64) - 0.5) / SH_C0)[..., None, :]
        arrays["shs"] = arrays["shs"].astype(arrays["rgb_colors"].dtype)
    missing = [k for k in _NPZ_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"{path}: missing keys {missing}; expected the paper's params_coarse keys {list(_NPZ_KEYS)}")
    fields = {}
    for key, base_ndim in _NPZ_KEYS.items():
        a = arrays[key]
        if key == "logit_opacities" and a.ndim >= 2 and a.shape[-1] == 1:
            a = a[..., 0]  # stored as (1, N, 1)
            base = 1
        else:
            base = base_ndim
        if a.ndim == base + 1:
            if a.shape[0] != 1:
                raise ValueError(f"{path}: {key} has {a.shape[0]} time steps (shape {a.shape}), expected 1")
            a = a[0]
        elif a.ndim != base:
            raise ValueError(f"{path}: {key} has shape {a.shape}, expected {base} or {base + 1} dimensions")
        if a.dtype.kind != "f":
            raise ValueError(f"{path}: {key} has dtype {a.dtype}, expected floating point")
        fields[key] = a
    dtype = np.float64 if fields["means3D"].dtype == np.float64 else np.float32
    ids = arrays.get("object_ids")
    if ids is not None and ids.dtype.kind == "f":
        ids = ids.astype(dtype)
    try:
        return Gaussians(fields["means3D"].astype(dtype), fields["unnorm_rotations"].astype(dtype),
                         fields["log_scales"].astype(dtype), fields["logit_opacities"].astype(dtype),
                         fields["shs"].astype(dtype), ids, arrays.get("offsets"))
    except (ValueError, TypeError) as e:
        raise ValueError(f"{path}: {e}") from e
