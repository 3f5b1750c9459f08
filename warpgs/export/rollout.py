"""Rollout: one scene's Gaussians moving over frames, the unit every exporter writes."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch

from ..core import ops
from ..core.cameras import Cameras
from ..core.gaussians import Gaussians
from ..model import DynamicsModel, RolloutDiverged, rollout
from ..utils.checks import check_int, check_tensor

__all__ = ["Rollout", "usd_name"]

_FLOATS = (torch.float32, torch.float64)


def usd_name(text: str) -> str:
    """``text`` as a valid USD prim name: other characters become '_', a leading digit gets a '_' before it."""
    out = "".join(c if c.isalnum() or c == "_" else "_" for c in text)
    return out if out and (out[0].isalpha() or out[0] == "_") else f"_{out}"


@dataclass
class Rollout:
    """A scene over T frames: fixed appearance, moving centres and orientations.

    gaussians: one scene's Gaussians (appearance: scales, opacities, SH; object ids);
        its ``means`` / ``quats`` are ignored in favour of frame 0 of the trajectory.
    positions: Gaussian centres [m] per frame, shape (T, N, 3).
    quats: orientations per frame, shape (T, N, 4), w, x, y, z (normalised on export).
    cameras: the rig the scene was recorded with, or None.
    name: the scene's name (a USD prim name: letters, digits, underscores).
    input_frames: how many leading frames were given rather than predicted.
    """

    gaussians: Gaussians
    positions: torch.Tensor
    quats: torch.Tensor
    cameras: Cameras | None = None
    name: str = "scene"
    input_frames: int = 3

    def __post_init__(self) -> None:
        if not isinstance(self.gaussians, Gaussians):
            raise TypeError(f"gaussians: expected warpgs.Gaussians, got {type(self.gaussians).__name__}")
        if self.gaussians.num_scenes != 1:
            raise ValueError(f"gaussians: expected one scene, got a packed batch of {self.gaussians.num_scenes}")
        n = len(self.gaussians)
        self.positions = check_tensor("positions", self.positions, (None, n, 3), dtypes=_FLOATS)
        t = len(self.positions)
        if t < 1:
            raise ValueError("positions: expected at least one frame, got 0")
        self.quats = check_tensor("quats", self.quats, (t, n, 4), dtypes=_FLOATS)
        if n and bool((self.quats.norm(dim=-1) < 1e-12).any()):
            raise ValueError("quats: zero-norm quaternions cannot be normalised")
        if self.cameras is not None and not isinstance(self.cameras, Cameras):
            raise TypeError(f"cameras: expected warpgs.Cameras or None, got {type(self.cameras).__name__}")
        if not isinstance(self.name, str) or not self.name or not (self.name[0].isalpha() or self.name[0] == "_") \
                or not all(c.isalnum() or c == "_" for c in self.name):
            raise ValueError(f"name: expected letters, digits and underscores starting with a letter, "
                             f"got {self.name!r}")
        self.input_frames = check_int("input_frames", self.input_frames, 0, t, why="the rollout's frames")

    @property
    def num_frames(self) -> int:
        return len(self.positions)

    @property
    def hard_object_ids(self) -> torch.Tensor:
        """Object index per Gaussian (N,) int64: the ids, their argmax if soft, zeros without ids."""
        ids = self.gaussians.object_ids
        if ids is None:
            return torch.zeros(len(self.gaussians), dtype=torch.int64, device=self.positions.device)
        return ids if ids.ndim == 1 else ids.argmax(1)

    def frame(self, t: int) -> Gaussians:
        """The Gaussians at frame ``t``."""
        if not -self.num_frames <= t < self.num_frames:
            raise ValueError(f"t: expected a frame in [0, {self.num_frames}), got {t}")
        return self.gaussians.replace(means=self.positions[t].to(self.gaussians.means),
                                      quats=self.quats[t].to(self.gaussians.quats))

    def object_transforms(self) -> torch.Tensor:
        """Rigid world transform of each object from frame 0 to every frame, (T, M, 4, 4) float64.

        Fitted per object (Umeyama) from frame 0's centres to frame t's: exact for rigid
        rollouts, the best rigid approximation otherwise.
        """
        ids = self.hard_object_ids.to(self.positions.device)
        m = int(ids.max()) + 1 if len(ids) else 1
        src = self.positions[0].detach().double()
        out = torch.eye(4, dtype=torch.float64).repeat(self.num_frames, m, 1, 1)
        for t in range(1, self.num_frames):  # one frame at a time: memory stays O(N)
            R, tr = ops.fit_rigid(src, self.positions[t].detach().double(), ids, m)
            out[t, :, :3, :3], out[t, :, :3, 3] = R.cpu(), tr.cpu()
        return out

    @classmethod
    def predict(cls, model: DynamicsModel, scene, id_mode: str = "vote", steps: int | None = None) -> "Rollout":
        """The model's rollout of a dataset scene (``warpgs.data.Scene``) from its first three frames.

        ``steps`` defaults to the rest of the scene's sequence; the three input frames are kept
        as the rollout's first frames.
        """
        g = scene.gaussians(0, id_mode)
        steps = scene.num_frames - 3 if steps is None else steps
        x, q = scene.moved(g, 0, range(3))
        with torch.no_grad():
            try:
                pred_x, pred_q = rollout(model.eval(), x, q[2], g.object_ids, steps)
            except RolloutDiverged as e:  # shown as the model left the scene, with a warning
                warnings.warn(f"{scene.path}: {e}; its last prediction is held for the remaining frames",
                              stacklevel=2)
                pred_x, pred_q = e.padded()
        return cls(g, torch.cat([x, pred_x]), torch.cat([q, pred_q]), scene.cameras, usd_name(scene.name),
                   input_frames=3)
