"""Physics priors: the step a network corrects (``ModelConfig.prior``).

With a prior the network predicts a correction to a prior step instead of the next state outright:
x_{t+1} = prior(x_{t-1}, x_t) + correction, the correction's last layer starting at zero, so an
untrained model is the prior. "none" is the paper's formulation (the output is the motion, as
``ModelConfig.parameterisation`` decodes it); "still" is x_t; "ballistic" is constant velocity plus
gravity, each object lifted back onto the table plane (z = 0) where the step would sink it; "rigid" is
the same for each object as a rigid body: its last motion (the rigid fit from t-1 to t, turning about its
centre) once more, plus gravity, lifted. Both may add Coulomb friction at the table (``friction``,
``ModelConfig.prior_friction``): an object on the table loses mu g a frame of its contact slip, so a
sliding one slows and a rolling one does not, which a network correcting a frictionless prior had to
learn and learned as a mean friction on everything. Per point, "ballistic" moves a turning object along chords: a
rolling ball turns ~80 degrees a frame, and its points land centimetres off. A network
applies the prior to the points it predicts: GS-Dynamics* to its control particles (voxel means),
whose lowest lies above an object's lowest Gaussian, so its table clip is coarser.
"""

from __future__ import annotations

import torch

from ..core import ops
from ..utils.conventions import FPS, GRAVITY

__all__ = ["PRIORS", "GRAVITY_PER_FRAME2", "CONTACT_HEIGHT", "prior_step", "lowest_heights", "lift_onto_table",
           "rigid_motion", "contact_slip", "table_friction"]

PRIORS = ("none", "still", "ballistic", "rigid")
GRAVITY_PER_FRAME2 = GRAVITY / FPS**2  # [m / frame^2]; one step is one video frame
CONTACT_HEIGHT = 0.015  # [m] an object whose lowest Gaussian is this low rubs on the table (visible-only
# Gaussians of a resting object float up to about a centimetre above it)


def lowest_heights(x: torch.Tensor, group: torch.Tensor, num_groups: int) -> torch.Tensor:
    """(num_groups,) the lowest z of each group's points; ``group`` (N,) in [0, num_groups)."""
    return torch.full((num_groups,), float("inf"), dtype=x.dtype, device=x.device).scatter_reduce(
        0, group, x[:, 2], reduce="amin")


def lift_onto_table(x: torch.Tensor, group: torch.Tensor, num_groups: int) -> torch.Tensor:
    """(N,) how far each point's group (an object) must rise for its lowest point to reach z = 0
    (0 where it is above the table); ``group`` (N,) in [0, num_groups)."""
    return (-lowest_heights(x, group, num_groups)).clamp_min(0)[group]


def rigid_motion(x_prev: torch.Tensor, x_t: torch.Tensor, group: torch.Tensor,
                 num_groups: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each group's (object's) last rigid motion: the rotation (G, 3, 3) that best takes its points
    from t-1 to t about their centres, and the centres (G, 3) at t-1 and t."""
    R, _ = ops.fit_rigid(x_prev, x_t, group, num_groups)
    c_prev, c_t = ops.voxel_pool(torch.cat([x_prev, x_t], 1), group, num_groups).split(3, 1)
    return R, c_prev, c_t


def contact_slip(x_prev: torch.Tensor, x_t: torch.Tensor, group: torch.Tensor, num_groups: int) -> torch.Tensor:
    """(G, 3) [m / frame] each group's velocity over the last frame at the table point below its centre:
    v + omega x (q - c_t), with v the centre's motion, omega the rotation's axis times angle (per
    frame) and q the centre dropped to z = 0. Zero for a ball rolling without slipping (at any
    speed: a ball of 3.5 cm radius at 5 cm a frame turns 80 degrees a frame) and for a resting
    object; the sliding velocity for a ball pushed without spin or a sliding cube.
    """
    return _slip(*rigid_motion(x_prev, x_t, group, num_groups))


def _slip(R: torch.Tensor, c_prev: torch.Tensor, c_t: torch.Tensor) -> torch.Tensor:
    # omega = axis * angle from R's antisymmetric part (= axis * sin(angle)); the factor
    # angle / sin(angle) is held constant in the backward pass (the angle's gradient is singular at 0).
    axis_sin = 0.5 * torch.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    with torch.no_grad():
        sin = axis_sin.norm(dim=1)
        cos = 0.5 * (R.diagonal(dim1=1, dim2=2).sum(1) - 1)
        scale = torch.where(sin > 1e-6, torch.atan2(sin, cos) / sin.clamp_min(1e-6), torch.ones_like(sin))
    omega = axis_sin * scale[:, None]
    down = torch.stack([torch.zeros_like(c_t[:, 2]), torch.zeros_like(c_t[:, 2]), -c_t[:, 2]], 1)
    return (c_t - c_prev) + torch.cross(omega, down, dim=1)


def table_friction(slip: torch.Tensor, lowest: torch.Tensor, friction: float) -> torch.Tensor:
    """(G, 2) [m / frame] the change of each group's horizontal velocity in one frame by Coulomb friction
    with coefficient ``friction``: mu g against its horizontal contact ``slip`` (G, 3), at most the slip
    itself (friction stops the sliding, it does not reverse it), for groups whose ``lowest`` (G,) point
    is within ``CONTACT_HEIGHT`` of the table; zero for a rolling ball, whose slip is zero."""
    slip_xy = slip[:, :2]
    with torch.no_grad():  # the factor, not the direction, is held constant (|slip|'s gradient is singular at 0)
        speed = slip_xy.norm(dim=1)
        touching = lowest < CONTACT_HEIGHT
        factor = torch.where(touching & (speed > 1e-9),
                             torch.clamp(friction * GRAVITY_PER_FRAME2 / speed.clamp_min(1e-9), max=1.0),
                             torch.zeros_like(speed))
    return -slip_xy * factor[:, None]


def prior_step(prior: str, x_prev: torch.Tensor, x_t: torch.Tensor, group: torch.Tensor,
               num_groups: int, friction: float = 0.0) -> torch.Tensor:
    """(N, 3) positions at t+1 by ``prior`` ("still", "ballistic" or "rigid") from positions (N, 3) at t-1
    and t; ``group`` (N,) numbers each point's (scene, object): the bodies "rigid" fits and both lift.
    ``friction`` > 0 ("ballistic" and "rigid"): each object on the table also loses ``table_friction``
    of its contact slip (from the rigid fit t-1 -> t)."""
    if prior == "still":
        return x_t
    if prior not in ("ballistic", "rigid"):
        raise ValueError(f"prior: expected 'still', 'ballistic' or 'rigid', got {prior!r}")
    if friction < 0:
        raise ValueError(f"friction: expected a coefficient >= 0, got {friction!r}")
    if prior == "ballistic":
        x = 2 * x_t - x_prev
    if prior == "rigid" or friction > 0:
        R, c_prev, c_t = rigid_motion(x_prev, x_t, group, num_groups)
    if prior == "rigid":
        # Each object's motion from t-1 to t again, turning about its centre: constant linear and
        # angular velocity (a rolling ball turns ~80 degrees a frame, which "ballistic" extrapolates as chords).
        x = torch.einsum("nij,nj->ni", R[group], x_t - c_t[group]) + (2 * c_t - c_prev)[group]
    if friction > 0:
        dv = table_friction(_slip(R, c_prev, c_t), lowest_heights(x_t, group, num_groups), friction)[group]
        x = x + torch.cat([dv, torch.zeros_like(dv[:, :1])], 1)
    # Gravity as a Python scalar, not a tensor built from a list: that would be a host-to-device copy,
    # which a CUDA graph capture (warpgs.step's captured steps) refuses.
    x = torch.cat([x[:, :2], x[:, 2:] - GRAVITY_PER_FRAME2], 1)
    lift = lift_onto_table(x, group, num_groups)
    return x + torch.stack([torch.zeros_like(lift), torch.zeros_like(lift), lift], 1)
