"""The dynamics networks, by ``ModelConfig.architecture``: the interface every one implements.

A network is a :class:`DynamicsNetwork` built from the :class:`ModelConfig` alone and registered
under its architecture name with :func:`register_network`. :class:`DynamicsModel` checks the
inputs, calls :meth:`DynamicsNetwork.forward` the same way for every network and turns the
rotations it returns into quaternions; it never asks which network it holds. Every module in this
folder is imported below, so adding a network is adding one file here (or registering a class
anywhere before its config is made).
"""

from __future__ import annotations

import importlib
import pkgutil
from typing import TYPE_CHECKING

import torch
from torch import nn

from ..priors import contact_slip, prior_step
from ..registry import NETWORKS, register_network

if TYPE_CHECKING:
    from ..config import ModelConfig
    from ..plan import StepPlan

__all__ = ["NETWORKS", "DynamicsNetwork", "input_features", "input_width", "predicted_positions", "register_network",
           "start_at_prior"]

class DynamicsNetwork(nn.Module):
    """What :class:`DynamicsModel` runs: ``cls(config)`` builds it; its weights are the model's ``net.*``.

    ``plans_fixed_shapes``: whether :meth:`plan_levels` is implemented, i.e. whether
    ``DynamicsModel.plan`` can make a :class:`StepPlan` (a step that reads nothing back to the host).
    """

    plans_fixed_shapes = False

    def forward(self, positions: torch.Tensor, object_ids: torch.Tensor, membership: torch.Tensor,
                offsets: torch.Tensor, plan: StepPlan | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Next positions (N, 3) and each Gaussian's rotation increment (N, 3, 3) over the step.

        Args:
            positions: (3, N, 3) [m] checked positions at t-2, t-1, t.
            object_ids: the ids as given, (N,) hard or (N, M) soft.
            membership: (N, M) ID vectors of the positions' dtype (``membership()``).
            offsets: (B+1,) packed-scene boundaries.
            plan: given only to a network with ``plans_fixed_shapes``; it then keeps to the
                plan's shapes, reads nothing back to the host and ORs its ``FLAG_*`` into ``plan.flags``.
        """
        raise NotImplementedError

    def plan_levels(self, x_t: torch.Tensor, membership: torch.Tensor,
                    offsets: torch.Tensor) -> tuple[list[int], dict]:
        """(rows of every coarse level, knn search stages of every level pair) for positions ``x_t`` (N, 3)."""
        raise NotImplementedError


def input_width(config: ModelConfig) -> int:
    """How many inputs :func:`input_features` gives a point."""
    return 8 + (3 if config.contact_slip else 0)


def input_features(positions: torch.Tensor, config: ModelConfig, group: torch.Tensor,
                   num_groups: int) -> torch.Tensor:
    """Per-point inputs [v_{t-1}, v_t, z_{t-1}, z_t] (normalised) from (3, P, 3) positions, then with
    ``config.contact_slip`` the slip (normalised like the velocities) of the point's group, ``group``
    (P,) numbering each point's (scene, object) in [0, num_groups)."""
    x_prev2, x_prev, x_t = positions
    features = [(x_prev - x_prev2) / config.velocity_scale, (x_t - x_prev) / config.velocity_scale,
                x_prev[:, 2:] / config.height_scale, x_t[:, 2:] / config.height_scale]
    if config.contact_slip:
        features.append(contact_slip(x_prev, x_t, group, num_groups)[group] / config.velocity_scale)
    return torch.cat(features, dim=1)


def predicted_positions(positions: torch.Tensor, output: torch.Tensor, group: torch.Tensor, num_groups: int,
                        config: ModelConfig) -> torch.Tensor:
    """Predicted positions at t+1 from (3, P, 3) positions and a network's normalised output (P, 3):
    the prior step plus the output as a correction (``config.prior``), or without a prior the output
    decoded by ``config.parameterisation``. ``group`` (P,) numbers each point's (scene, object) in
    [0, num_groups), which the priors lift onto the table (and "rigid" fits) as one."""
    x_prev, x_t = positions[1], positions[2]
    motion = output * config.velocity_scale
    if config.prior != "none":
        return prior_step(config.prior, x_prev, x_t, group, num_groups, config.prior_friction) + motion
    return x_t + motion if config.parameterisation == "velocity" else x_t + (x_t - x_prev) + motion


def start_at_prior(head: nn.Module, config: ModelConfig) -> None:
    """With a prior, zero the last Linear layer of ``head`` (the correction), so an untrained model is its prior."""
    if config.prior == "none":
        return
    last = [m for m in head.modules() if isinstance(m, nn.Linear)][-1]
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)


for _module in pkgutil.iter_modules(__path__):
    importlib.import_module(f"{__name__}.{_module.name}")
