"""Reference predictors every table is compared against.

All share ``rollout``'s signature: three input frames (3, N, 3), rotations
(N, 4), object ids, steps -> positions (steps, N, 3), rotations (steps, N, 4).
"""

from __future__ import annotations

import torch

from ..core.gaussians import scene_index
from ..model.priors import GRAVITY_PER_FRAME2, lift_onto_table

__all__ = ["stay_still", "constant_velocity", "constant_velocity_gravity", "REFERENCE_PREDICTORS"]


def stay_still(positions, quats, object_ids, steps: int, offsets=None):
    """Every Gaussian stays where it is at t."""
    return positions[2].expand(steps, -1, -1).clone(), quats.expand(steps, -1, -1).clone()


def constant_velocity(positions, quats, object_ids, steps: int, offsets=None):
    """x_{t+k} = x_t + k v_t."""
    v = positions[2] - positions[1]
    k = torch.arange(1, steps + 1, dtype=positions.dtype, device=positions.device)[:, None, None]
    return positions[2] + k * v, quats.expand(steps, -1, -1).clone()


def constant_velocity_gravity(positions, quats, object_ids, steps: int, offsets=None):
    """Constant velocity plus gravity, each object lifted back onto the table (z >= 0) when it would sink."""
    ids = object_ids if object_ids.ndim == 1 else object_ids.argmax(1)
    scene = scene_index(offsets, len(ids), ids.device)
    group = scene * (int(ids.max()) + 1) + ids
    x, v = positions[2].clone(), positions[2] - positions[1]
    out = []
    for _ in range(steps):
        v = v.clone()
        v[:, 2] -= GRAVITY_PER_FRAME2
        x = x + v
        lift = lift_onto_table(x, group, int(group.max()) + 1)
        x[:, 2] += lift
        v[:, 2] = torch.where(lift > 0, torch.zeros_like(v[:, 2]), v[:, 2])
        out.append(x)
    return torch.stack(out), quats.expand(steps, -1, -1).clone()


REFERENCE_PREDICTORS = {"stay still": stay_still, "constant velocity": constant_velocity,
                        "constant velocity + gravity": constant_velocity_gravity}
