"""The dynamics model: input checks, the network of ``ModelConfig.architecture``, rotations, plans.

The network (``warpgs.model.networks``) knows no physics: it maps normalised per-Gaussian
features [v_{t-1}, v_t, z_{t-1}, z_t] to a normalised velocity (or acceleration), integrates it
and returns next positions and rotation increments. This wrapper checks the inputs, builds the ID
vectors and applies the rotations to the Gaussians. Training, ``rollout`` and ``warpgs.step`` all
go through :meth:`DynamicsModel.forward`.
"""

from __future__ import annotations

import json
import math
import os
from importlib import resources
from pathlib import Path

import torch
from torch import nn

from ..formats.checkpoint import check_model_checkpoint
from ..kernels.voxel import CELL_BITS
from ..utils.atomic import atomic_write
from ..utils.checks import (
    check_int,
    check_object_count,
    check_offsets,
    check_quats,
    check_tensor,
    checked_range,
    trusted_values,
    value_range,
)
from .config import ModelConfig
from .networks import NETWORKS
from .plan import StepPlan
from .rotations import matrix_to_quat, quat_multiply

__all__ = ["DynamicsModel", "rollout", "RolloutDiverged", "ROLLOUT_BOUND_M", "membership", "PRETRAINED",
           "bundled_checkpoints", "resolve_checkpoint"]

# A predicted point this far from the world origin [m] has left any tabletop scene: the rollout has
# diverged (well inside the 1.3 km span that voxel pooling's keys hold at 2 cm cells).
ROLLOUT_BOUND_M = 100.0

PRETRAINED = "default_quick"  # assets/checkpoints: trained by `python -m warpgs.train` (quick preset)


def membership(object_ids: torch.Tensor, num_gaussians: int, object_centric: bool) -> torch.Tensor:
    """ID vectors w (N, M): one-hot for hard ids (N,), soft ids as given, all ones without objects."""
    if not object_centric:
        return torch.ones(num_gaussians, 1, device=object_ids.device)
    if object_ids.ndim == 1:
        if object_ids.dtype != torch.int64:
            raise TypeError(f"object_ids: hard ids must be int64, got {object_ids.dtype}")
        if not num_gaussians:
            return torch.zeros(0, 1, device=object_ids.device)
        lo, hi = value_range(object_ids)
        if lo < 0:
            raise ValueError("object_ids: hard ids must be >= 0")
        check_object_count("object_ids", hi)  # before allocating (N, hi + 1)
        # A scatter, not one_hot, which checks the (just checked) range again with two host reads.
        return torch.zeros(num_gaussians, hi + 1, device=object_ids.device).scatter_(1, object_ids[:, None], 1.0)
    span = checked_range(object_ids) if object_ids.is_floating_point() else None
    if span:
        lo, hi = span
        if not (math.isfinite(lo) and math.isfinite(hi) and lo >= 0):
            raise ValueError(f"object_ids: soft ids must be finite and >= 0, got values in {lo}..{hi}")
    return object_ids.float()


PLAN_HEADROOM = 2.0  # a planned coarse level holds this many times the clusters it had when planned
PLAN_MIN_SPARE = 64  # ... and at least this many more


class DynamicsModel(nn.Module):
    """Predicts every Gaussian's next position and rotation from its last three positions.

    Args:
        config: :class:`ModelConfig` (defaults: the paper's main model).
    """

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = ModelConfig() if config is None else config
        self.net = NETWORKS[self.config.architecture](self.config)

    def forward(self, positions: torch.Tensor, quats: torch.Tensor, object_ids: torch.Tensor,
                offsets: torch.Tensor | None = None, plan: StepPlan | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """One step.

        Args:
            positions: (3, N, 3) [m] positions at t-2, t-1, t (float32, or float64 for a model
                converted with ``.double()``, e.g. for finite-difference checks).
            quats: (N, 4) rotations w, x, y, z at t, of the positions' dtype.
            object_ids: (N,) int64 object index, or (N, M) soft membership.
            offsets: (B+1,) int64 packed-scene boundaries (None: one scene).
            plan: a :class:`StepPlan` from :meth:`plan` for inputs like these: the step then
                has fixed shapes and reads nothing back to the host (shapes, dtypes and
                devices are still checked; bad values set ``plan.flags`` instead of raising).

        Returns:
            positions (N, 3) and unit quaternions (N, 4) at t+1.
        """
        if plan is not None:
            return self._planned_forward(positions, quats, object_ids, offsets, plan)
        positions, quats, ids, offsets = self._checked_inputs(positions, quats, object_ids, offsets)
        with trusted_values():  # inputs checked above; the internal ops skip their host-side value checks
            return self._step(positions, quats, object_ids, ids, offsets)

    def _checked_inputs(self, positions, quats, object_ids, offsets):
        positions, quats, offsets = _checked_tensors(positions, quats, offsets)
        n = positions.shape[1]
        if offsets is None:
            offsets = torch.tensor([0, n], device=positions.device)
        ids = membership(object_ids, n, self.config.object_centric).to(positions.dtype)
        if ids.shape[0] != n:
            raise ValueError(f"object_ids: expected {n} rows, got {ids.shape[0]}")
        return positions, quats, ids, offsets

    def _check_fixed_shapes(self) -> None:
        if not self.net.plans_fixed_shapes:
            planning = " or ".join(repr(name) for name, cls in NETWORKS.items() if cls.plans_fixed_shapes)
            raise ValueError(f"plan: fixed-shape steps need architecture {planning}, not {self.config.architecture!r}")

    def plan(self, positions: torch.Tensor, quats: torch.Tensor, object_ids: torch.Tensor,
             offsets: torch.Tensor | None = None) -> StepPlan:
        """A :class:`StepPlan` for steps from inputs like these (checked here, with host reads).

        Each coarse level gets room for ``PLAN_HEADROOM`` times the clusters it has now (at
        least ``PLAN_MIN_SPARE`` more, at most the finer level's rows); the object count M,
        the scene count and the knn stages are fixed from these inputs.
        """
        self._check_fixed_shapes()
        positions, quats, ids, offsets = self._checked_inputs(positions, quats, object_ids, offsets)
        with trusted_values(), torch.no_grad():
            counts, knn_stages = self.net.plan_levels(positions[2], ids, offsets)
        capacities, rows = [], positions.shape[1]
        for count in counts:
            rows = min(rows, max(math.ceil(PLAN_HEADROOM * count), count + PLAN_MIN_SPARE))
            capacities.append(rows)
        flags = torch.zeros((), dtype=torch.int32, device=positions.device)
        return StepPlan(ids.shape[1], tuple(capacities), knn_stages, offsets, flags)

    def _planned_forward(self, positions, quats, object_ids, offsets, plan: StepPlan):
        self._check_fixed_shapes()
        with trusted_values():  # shapes, dtypes and devices only: values are flagged on the device
            positions, quats, offsets = _checked_tensors(positions, quats, offsets)
            n = positions.shape[1]
            offsets = plan.offsets if offsets is None else offsets
            if offsets.shape != plan.offsets.shape:
                raise ValueError(f"plan: made for {len(plan.offsets) - 1} scenes, got {len(offsets) - 1} scenes")
            m = plan.num_objects
            bad_ids = self._planned_ids_check(object_ids, n, m)
            if not self.config.object_centric:
                ids = torch.ones(n, 1, dtype=positions.dtype, device=positions.device)
            elif object_ids.ndim == 1:
                ids = torch.zeros(n, m, dtype=positions.dtype, device=positions.device).scatter_(
                    1, object_ids.clamp(0, m - 1)[:, None], 1.0)
            else:
                ids = object_ids.to(positions.dtype)
            reach = (1 << (CELL_BITS - 1)) * min(self.config.voxel_sizes)
            plan.flags.bitwise_or_(bad_ids * StepPlan.FLAG_BAD_IDS
                                   + (~(torch.isfinite(positions).all() & torch.isfinite(quats).all())).int()
                                   * StepPlan.FLAG_NON_FINITE
                                   + (positions[2].abs().amax() >= reach).int() * StepPlan.FLAG_OUT_OF_GRID)
            return self._step(positions, quats, object_ids, ids, offsets, plan)

    def _planned_ids_check(self, object_ids: torch.Tensor, n: int, m: int) -> torch.Tensor:
        """() int32: 1 where the ids do not fit the plan's M (checked on the device)."""
        if not isinstance(object_ids, torch.Tensor):
            raise TypeError(f"object_ids: expected a torch.Tensor, got {type(object_ids).__name__}")
        if not self.config.object_centric:
            return torch.zeros((), dtype=torch.int32, device=object_ids.device)
        if object_ids.ndim == 1:
            if object_ids.dtype != torch.int64 or len(object_ids) != n:
                raise ValueError(f"object_ids: expected ({n},) int64 hard ids, got {object_ids.dtype} "
                                 f"{tuple(object_ids.shape)}")
            return ((object_ids < 0) | (object_ids >= m)).any().int()
        if tuple(object_ids.shape) != (n, m) or not object_ids.is_floating_point():
            raise ValueError(f"object_ids: the plan expects ({n}, {m}) float soft ids, got {object_ids.dtype} "
                             f"{tuple(object_ids.shape)}")
        return (~(torch.isfinite(object_ids).all() & (object_ids >= 0).all())).int()

    def _step(self, positions, quats, object_ids, ids, offsets, plan: StepPlan | None = None):
        q_t = quats / quats.norm(dim=1, keepdim=True)
        next_x, delta = self.net(positions, object_ids, ids, offsets, plan)
        return next_x, quat_multiply(matrix_to_quat(delta), q_t)

    # -- checkpoints ---------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> None:
        """Write config and weights (atomically); read back with :meth:`load`."""
        with atomic_write(path) as tmp:
            torch.save({"config": self.config.to_dict(), "state_dict": self.state_dict()}, tmp)

    @classmethod
    def load(cls, path: str | os.PathLike, map_location="cpu") -> "DynamicsModel":
        """Read a checkpoint written by :meth:`save`. Loading never executes code (weights_only)."""
        path = Path(path)
        try:
            ckpt = torch.load(path, map_location=map_location, weights_only=True)
        except Exception as e:  # noqa: BLE001  (torch raises several types for bad files)
            raise ValueError(f"{path}: not a readable warpgs checkpoint ({e})") from e
        if not isinstance(ckpt, dict) or "config" not in ckpt or "state_dict" not in ckpt:
            raise ValueError(f"{path}: expected a dict with 'config' and 'state_dict'")
        try:
            config = ModelConfig.from_dict(ckpt["config"])
        except (ValueError, TypeError) as e:  # the config's own checks: a field of the wrong type or range
            raise ValueError(f"{path}: config: {str(e).removeprefix('config: ')}") from e
        check_model_checkpoint(path, config, ckpt["state_dict"], lambda: cls(config))  # before allocating
        model = cls(config)
        model.load_state_dict(ckpt["state_dict"])
        return model

    @classmethod
    def from_pretrained(cls, name_or_path: str | os.PathLike | None = None) -> "DynamicsModel":
        """A bundled model by name (``bundled_checkpoints()``; no argument: the default run's), or any
        file written by :meth:`save`."""
        path, _ = resolve_checkpoint(PRETRAINED if name_or_path is None else name_or_path)
        return cls.load(path)


def bundled_checkpoints() -> list[str]:
    """Names of the models in assets/checkpoints (each a ``NAME.pt`` beside a ``NAME.json`` that says
    what produced it: scenarios, config, commit, data)."""
    folder = resources.files("warpgs.assets") / "checkpoints"
    return sorted(p.name[:-3] for p in folder.iterdir() if p.name.endswith(".pt"))


def resolve_checkpoint(name_or_path: str | os.PathLike) -> tuple[Path, dict]:
    """(model file, its description from NAME.json or {}) of a bundled name or a path."""
    text = str(name_or_path)
    if text in bundled_checkpoints():
        folder = Path(str(resources.files("warpgs.assets") / "checkpoints"))
        info = folder / f"{text}.json"
        return folder / f"{text}.pt", json.loads(info.read_text()) if info.is_file() else {}
    path = Path(name_or_path)
    if not path.is_file():
        raise ValueError(f"checkpoint: {text!r} is neither a bundled model ({', '.join(bundled_checkpoints())}) "
                         f"nor a file")
    return path, {}


def _checked_tensors(positions, quats, offsets):
    """positions (3, N, 3) with N > 0, quats (N, 4) of their dtype and device, offsets (B+1,) or None
    (value checks only outside ``trusted_values()``)."""
    positions = check_tensor("positions", positions, (3, None, 3), dtypes=(torch.float32, torch.float64))
    n = positions.shape[1]
    if n == 0:
        raise ValueError("positions: the scene is empty (N=0)")
    quats = check_tensor("quats", quats, (n, 4), dtypes=(positions.dtype,), device=positions.device)
    check_quats("quats", quats)
    offsets = None if offsets is None else check_offsets("offsets", offsets, n, positions.device)
    return positions, quats, offsets


class RolloutDiverged(ValueError):
    """A rollout's prediction of step ``step`` (0-based, of ``steps``) was not finite (``extent`` None) or
    lay ``extent`` m from the origin, past ``ROLLOUT_BOUND_M``. ``positions`` (step + 1, N, 3) and ``quats``
    (step + 1, N, 4) hold the predictions up to and including that one, as the model made them, except
    that a non-finite one is replaced by the frame before it (a NaN cannot be scored or drawn)."""

    def __init__(self, step: int, steps: int, extent: float | None, positions: torch.Tensor, quats: torch.Tensor):
        where = "is not finite" if extent is None else f"reaches {extent:.3g} m from the origin"
        super().__init__(f"rollout diverged: the prediction of step {step + 1} of {steps} {where} "
                         f"(bound {ROLLOUT_BOUND_M:g} m)")
        self.step, self.steps, self.extent, self.positions, self.quats = step, steps, extent, positions, quats

    def padded(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(steps, N, 3) positions and (steps, N, 4) quats: the predictions, the diverged one held for the
        steps the rollout did not reach (a scene scored on them scores as the model left it)."""
        rest = self.steps - len(self.positions)
        return (torch.cat([self.positions, self.positions[-1:].expand(rest, -1, -1)]),
                torch.cat([self.quats, self.quats[-1:].expand(rest, -1, -1)]))


def rollout(model: DynamicsModel, positions: torch.Tensor, quats: torch.Tensor, object_ids: torch.Tensor,
            steps: int, offsets: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Autoregressive rollout from three frames ``positions`` (3, N, 3) and rotations ``quats`` (N, 4).

    Returns predicted positions (steps, N, 3) and quaternions (steps, N, 4); each
    prediction is fed back as the newest input frame. Raises :class:`RolloutDiverged` (with the
    predictions so far) at a prediction that is not finite or leaves ``ROLLOUT_BOUND_M``.
    """
    steps = check_int("steps", steps)
    history = list(positions.unbind(0))
    out_x, out_q = [], []
    for k in range(steps):
        before = quats
        x, quats = model(torch.stack(history[-3:]), quats, object_ids, offsets)
        history.append(x)
        out_x.append(x)
        out_q.append(quats)
        # One read-back a step: the positions' extent and whether every rotation is finite.
        extent, rotations_finite = torch.stack([x.detach().abs().max(),
                                                torch.isfinite(quats.detach()).all().to(x.dtype)]).tolist()
        if not (extent <= ROLLOUT_BOUND_M and rotations_finite):  # a NaN extent too
            finite = math.isfinite(extent) and bool(rotations_finite)
            if not finite:
                out_x[-1], out_q[-1] = history[-2], before
            raise RolloutDiverged(k, steps, extent if finite else None, torch.stack(out_x), torch.stack(out_q))
    return torch.stack(out_x), torch.stack(out_q)
