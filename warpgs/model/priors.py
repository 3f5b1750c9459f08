"""Physics priors: the step a network corrects (``ModelConfig.prior``).

With a prior the network predicts a correction to a prior step instead of the next state outright:
x_{t+1} = prior(x_{t-1}, x_t) + correction, the correction's last layer starting at zero, so an
untrained model is the prior. "none" is the paper's formulation (the output is the motion, as
``ModelConfig.parameterisation`` decodes it); "still" is x_t; "ballistic" is constant velocity plus
gravity, each object lifted back onto the table plane (z = 0) where the step would sink it; "rigid" is
the same for each object as a rigid body: its last motion (the rigid fit from t-1 to t, turning about its
centre) once more, plus gravity, lifted. Both may add Coulomb friction at the table (``friction``,
``ModelConfig.prior_friction``): an object on the table loses mu g a frame of its contact slip, so a
sliding one slows and a rolling one does not (a network correcting a frictionless prior learned a mean
friction on everything instead); "rigid" then turns a round body (``sphere_fit``) about its sphere's
centre and spins it up as a solid ball. Per point, "ballistic" moves a turning object along chords: a
rolling ball turns ~80 degrees a frame, and its points land centimetres off. A network
applies the prior to the points it predicts: GS-Dynamics* to its control particles (voxel means),
whose lowest lies above an object's lowest Gaussian, so its table clip is coarser.
"""

from __future__ import annotations

import torch

from ..core import ops
from ..utils.conventions import FPS, GRAVITY

__all__ = ["PRIORS", "GRAVITY_PER_FRAME2", "CONTACT_HEIGHT", "ROUND_RESIDUAL", "prior_step", "lowest_heights",
           "lift_onto_table", "rigid_motion", "contact_slip", "table_friction", "sphere_fit"]

PRIORS = ("none", "still", "ballistic", "rigid")
GRAVITY_PER_FRAME2 = GRAVITY / FPS**2  # [m / frame^2]; one step is one video frame
ROUND_RESIDUAL = 0.05  # a body whose points lie this close (rms, relative) to their fitted sphere rolls as a ball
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


def table_friction(slip: torch.Tensor, lowest: torch.Tensor, radius: torch.Tensor,
                   friction: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Coulomb friction with coefficient ``friction`` on groups whose ``lowest`` (G,) point is within
    ``CONTACT_HEIGHT`` of the table, against their horizontal contact ``slip`` (G, 3) [m / frame]:
    the change in one frame of each group's velocity (G, 3) [m / frame] and angular velocity (G, 3)
    [rad / frame]. A group with a ``radius`` (G,) > 0 [m] rolls as a solid ball: mu g slows its centre
    and (5 / 2) mu g / r spins it up, so its slip falls by (7 / 2) mu g a frame until it rolls (from no
    spin, at 5 / 7 of its speed); a body of radius 0 slides, its slip falling by mu g until it stops.
    Friction never reverses a slip."""
    slip_xy = torch.cat([slip[:, :2], torch.zeros_like(slip[:, 2:])], 1)
    g = friction * GRAVITY_PER_FRAME2
    with torch.no_grad():  # the share, not the direction, is held constant (|slip|'s gradient is singular at 0)
        speed = slip_xy.norm(dim=1)
        ball = radius > 0
        per_frame = torch.where(ball, 3.5 * g, g)  # the slip a frame of friction takes off
        slows = (lowest < CONTACT_HEIGHT) & (speed > 1e-9)
        # the share of the slip taken off the centre's velocity (for a ball, 2 / 7 of what friction takes)
        share = torch.where(slows, (per_frame / speed.clamp_min(1e-9)).clamp(max=1.0) * g / per_frame, 0.0)
        up = torch.zeros_like(slip_xy)
        up[:, 2] = 1
        spin = torch.cross(up, slip_xy, dim=1) * (2.5 * share * ball / radius.clamp_min(1e-6))[:, None]
    return -slip_xy * share[:, None], spin


def _rotation(w: torch.Tensor) -> torch.Tensor:
    """(G, 3, 3) rotations by axis-angle vectors (G, 3) (Rodrigues)."""
    angle = w.norm(dim=1)
    axis = w / angle.clamp_min(1e-12)[:, None]
    zero = torch.zeros_like(angle)
    K = torch.stack([zero, -axis[:, 2], axis[:, 1], axis[:, 2], zero, -axis[:, 0], -axis[:, 1], axis[:, 0], zero],
                    1).view(-1, 3, 3)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(K)
    return eye + torch.sin(angle)[:, None, None] * K + (1 - torch.cos(angle))[:, None, None] * (K @ K)


def sphere_fit(x: torch.Tensor, group: torch.Tensor, num_groups: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Each group's best sphere through its points (N, 3), by least squares on |x - c|^2 = r^2 (linear in
    c and r^2 - |c|^2; exact from a partial cover, as visible-only Gaussians give): radii (G,) [m], 0 for a
    group whose points lie off their sphere by more than ``ROUND_RESIDUAL`` of its radius (rms) or with
    fewer than 8 points, and the centres (G, 3). No gradients (the fit classifies; it is not learned)."""
    with torch.no_grad():
        centroid = ops.voxel_pool(x, group, num_groups)
        y = (x - centroid[group]).double()
        a = torch.cat([y, torch.ones_like(y[:, :1])], 1)  # (N, 4)
        A = torch.zeros(num_groups, 4, 4, dtype=y.dtype, device=y.device).index_add_(
            0, group, a[:, :, None] * a[:, None])
        b = torch.zeros(num_groups, 4, dtype=y.dtype, device=y.device).index_add_(
            0, group, a * y.square().sum(1, keepdim=True))
        ridge = 1e-9 * A.diagonal(dim1=1, dim2=2).sum(1).clamp_min(1e-12)[:, None, None] * torch.eye(4, dtype=y.dtype,
                                                                                                   device=y.device)
        p = torch.linalg.solve_ex(A + ridge, b[:, :, None])[0][:, :, 0]  # no error check: no host sync (CUDA graphs)
        offset = 0.5 * p[:, :3]
        radius = (p[:, 3] + offset.square().sum(1)).clamp_min(0).sqrt()
        off = (y - offset[group]).norm(dim=1) - radius[group]
        count = torch.zeros(num_groups, dtype=y.dtype, device=y.device).index_add_(0, group, torch.ones_like(off))
        rms = (torch.zeros_like(count).index_add_(0, group, off.square()) / count.clamp_min(1)).sqrt()
        round_ = (count >= 8) & (rms < ROUND_RESIDUAL * radius) & torch.isfinite(radius)
        return torch.where(round_, radius, 0.0).to(x.dtype), (centroid.double() + offset).to(x.dtype)


def prior_step(prior: str, x_prev: torch.Tensor, x_t: torch.Tensor, group: torch.Tensor,
               num_groups: int, friction: float = 0.0) -> torch.Tensor:
    """(N, 3) positions at t+1 by ``prior`` ("still", "ballistic" or "rigid") from positions (N, 3) at t-1
    and t; ``group`` (N,) numbers each point's (scene, object): the bodies "rigid" fits and both lift.
    ``friction`` > 0 ("ballistic" and "rigid"): each object on the table also loses ``table_friction``
    of its contact slip (from the rigid fit t-1 -> t); with "rigid" a round body (``sphere_fit``) turns
    about its sphere's centre and friction spins it up."""
    if prior == "still":
        return x_t
    if prior not in ("ballistic", "rigid"):
        raise ValueError(f"prior: expected 'still', 'ballistic' or 'rigid', got {prior!r}")
    if friction < 0:
        raise ValueError(f"friction: expected a coefficient >= 0, got {friction!r}")
    if prior == "ballistic":
        x = 2 * x_t - x_prev
        if friction > 0:  # every body slides: "ballistic" has no sphere
            R, c_prev, c_t = rigid_motion(x_prev, x_t, group, num_groups)
            not_round = torch.zeros(num_groups, dtype=x_t.dtype, device=x_t.device)
            dv, _ = table_friction(_slip(R, c_prev, c_t), lowest_heights(x_t, group, num_groups), not_round, friction)
            x = x + dv[group]
    elif friction == 0:
        # Each object's motion from t-1 to t again, turning about its centre: constant linear and angular
        # velocity (a rolling ball turns ~80 degrees a frame, which "ballistic" extrapolates as chords).
        R, c_prev, c_t = rigid_motion(x_prev, x_t, group, num_groups)
        x = torch.einsum("nij,nj->ni", R[group], x_t - c_t[group]) + (2 * c_t - c_prev)[group]
    else:
        # A round body turns about its sphere's centre, not about the centroid of the Gaussians some view
        # saw (a ball's upper half: its centroid circles the centre and moves unevenly), and friction
        # spins it up; the offset centroid -> centre is fixed in the body, so the centre at t-1 follows.
        R, c_prev, c_t = rigid_motion(x_prev, x_t, group, num_groups)
        radius, centre = sphere_fit(x_t, group, num_groups)
        offset = torch.where((radius > 0)[:, None], centre - c_t, torch.zeros_like(c_t)).detach()
        centre_t = c_t + offset
        centre_prev = c_prev + torch.einsum("gji,gj->gi", R, offset)  # R^T offset
        lowest = torch.where(radius > 0, centre_t[:, 2] - radius, lowest_heights(x_t, group, num_groups))
        dv, spin = table_friction(_slip(R, centre_prev, centre_t), lowest, radius, friction)
        R = _rotation(spin) @ R
        x = torch.einsum("nij,nj->ni", R[group], x_t - centre_t[group]) + (2 * centre_t - centre_prev + dv)[group]
    # Gravity as a Python scalar, not a tensor built from a list: that would be a host-to-device copy,
    # which a CUDA graph capture (warpgs.step's captured steps) refuses.
    x = torch.cat([x[:, :2], x[:, 2:] - GRAVITY_PER_FRAME2], 1)
    lift = lift_onto_table(x, group, num_groups)
    return x + torch.stack([torch.zeros_like(lift), torch.zeros_like(lift), lift], 1)
