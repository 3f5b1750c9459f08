"""Physics priors: the step a network corrects (``ModelConfig.prior``).

With a prior the network predicts a correction to a prior step instead of the next state outright:
x_{t+1} = prior(x_{t-1}, x_t) + correction, the correction's last layer starting at zero, so an
untrained model is the prior. "none" is the paper's formulation (the output is the motion, as
``ModelConfig.parameterisation`` decodes it); "still" is x_t; "ballistic" is constant velocity plus
gravity, each object lifted back onto the table plane (z = 0) where the step would sink it. A network
applies the prior to the points it predicts: GS-Dynamics* to its control particles (voxel means),
whose lowest lies above an object's lowest Gaussian, so its table clip is coarser.
"""

from __future__ import annotations

import torch

from ..utils.conventions import FPS, GRAVITY

__all__ = ["PRIORS", "GRAVITY_PER_FRAME2", "prior_step", "lift_onto_table"]

PRIORS = ("none", "still", "ballistic")
GRAVITY_PER_FRAME2 = GRAVITY / FPS**2  # [m / frame^2]; one step is one video frame


def lift_onto_table(x: torch.Tensor, group: torch.Tensor, num_groups: int) -> torch.Tensor:
    """(N,) how far each point's group (an object) must rise for its lowest point to reach z = 0
    (0 where it is above the table); ``group`` (N,) in [0, num_groups)."""
    lowest = torch.full((num_groups,), float("inf"), dtype=x.dtype, device=x.device).scatter_reduce(
        0, group, x[:, 2], reduce="amin")
    return (-lowest).clamp_min(0)[group]


def prior_step(prior: str, x_prev: torch.Tensor, x_t: torch.Tensor, group: torch.Tensor,
               num_groups: int) -> torch.Tensor:
    """(N, 3) positions at t+1 by ``prior`` ("still" or "ballistic") from positions (N, 3) at t-1 and t;
    ``group`` (N,) numbers each point's (scene, object), rigidly lifted onto the table by "ballistic"."""
    if prior == "still":
        return x_t
    if prior != "ballistic":
        raise ValueError(f"prior: expected 'still' or 'ballistic', got {prior!r}")
    gravity = torch.tensor([0.0, 0.0, GRAVITY_PER_FRAME2], dtype=x_t.dtype, device=x_t.device)
    x = 2 * x_t - x_prev - gravity
    lift = lift_onto_table(x, group, num_groups)
    return x + torch.stack([torch.zeros_like(lift), torch.zeros_like(lift), lift], 1)
