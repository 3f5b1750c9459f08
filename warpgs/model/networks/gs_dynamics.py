"""GS-Dynamics*: the paper's reimplementation of GS-Dynamics (DPI-Net particle dynamics) for action-free scenes.

As the paper's supplementary describes it:
- the dense Gaussians are grid-downsampled per object (2 cm for cube stacks, 4 cm for bowling)
  into control particles (cell means of the last three frames);
- a DPI-Net-style graph network runs on them: epsilon-ball neighbourhoods (object-agnostic, with
  an intra- / inter-object relation flag), several propagation steps, and per object a root node
  that gathers its particles and broadcasts back (DPI-Net's hierarchy for rigid bodies);
- each object's predicted particle motion is fitted by one rigid motion (Umeyama), so rigid
  objects stay rigid;
- the GS-Dynamics densification carries the control particles' motions back to every dense
  Gaussian by linear-blend skinning from its nearest control particles of the same object.

It implements the network interface (``DynamicsModel`` with ``ModelConfig(architecture="gs_dynamics")``,
its settings in ``ModelConfig.gs_dynamics``), so it trains with the same losses, sampler and schedule
and is evaluated the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ...core import ops
from ...core.gaussians import scene_index
from ...kernels.neighbors import KNN_MAX_K
from ...utils.checks import check_int
from ..config import ModelConfig
from . import DynamicsNetwork, input_features, input_width, predicted_positions, register_network, start_at_prior

__all__ = ["GSDynamicsConfig", "GSDynamicsNet"]


@dataclass(kw_only=True)
class GSDynamicsConfig:
    """grid_size [m]: control-particle grid; radius [m]: epsilon ball; steps: propagation steps;
    hidden: MLP width; skin_k: control particles blended per dense Gaussian."""

    grid_size: float = 0.04
    radius: float = 0.08
    steps: int = 3
    hidden: int = 64
    skin_k: int = 4

    def __post_init__(self) -> None:
        if not (self.grid_size > 0 and self.radius > 0):
            raise ValueError("grid_size, radius: expected > 0")
        for name in ("steps", "hidden", "skin_k"):
            setattr(self, name, check_int(name, getattr(self, name)))
        if self.skin_k > KNN_MAX_K:
            raise ValueError(f"skin_k: at most {KNN_MAX_K} neighbours (warpgs.ops.knn's limit), got {self.skin_k}")


def _mlp(c_in: int, hidden: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(c_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, c_out))


@register_network("gs_dynamics")
class GSDynamicsNet(DynamicsNetwork):
    """Control-particle graph network; ``forward`` maps dense features to dense motions (see module docs)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.model_config = config
        self.config = GSDynamicsConfig(**config.gs_dynamics)
        h = self.config.hidden
        self.node_encoder = _mlp(input_width(config), h, h)
        self.edge_encoder = _mlp(3 + 1 + 1 + 3, h, h)  # offset / radius, distance, same object, relative velocity
        self.message = nn.ModuleList(_mlp(3 * h, h, h) for _ in range(self.config.steps))
        self.update = nn.ModuleList(_mlp(2 * h, h, h) for _ in range(self.config.steps))
        self.root = nn.ModuleList(_mlp(h, h, h) for _ in range(self.config.steps))
        self.decoder = _mlp(h, h, 3)
        start_at_prior(self.decoder, config)

    def forward(self, positions, object_ids, membership, offsets, plan=None):
        """Each object is the argmax of ``membership``; ``object_ids`` and ``plan`` are not used."""
        cfg = self.config
        n, m = positions.shape[1], membership.shape[1]
        scene = scene_index(offsets, n)
        group = scene * m + membership.argmax(1)
        cluster, num = ops.voxel_clusters(positions[2].detach(), cfg.grid_size, groups=group)
        control = torch.stack([ops.voxel_pool(x, cluster, num) for x in positions])  # (3, P, 3)
        control_group = torch.zeros(num, dtype=torch.int64, device=positions.device).scatter_(0, cluster, group)
        x_t, v_t = control[2], control[2] - control[1]
        # Clusters are ordered by group = scene * M + object, hence by scene: scene offsets of the controls.
        control_offsets = torch.zeros(len(offsets), dtype=torch.int64, device=positions.device)
        control_offsets[1:] = torch.cumsum(torch.bincount(control_group // m, minlength=len(offsets) - 1), 0)
        idx, splits = ops.radius_neighbors(x_t.detach(), cfg.radius, offsets=control_offsets)
        receiver = torch.repeat_interleave(torch.arange(num, device=positions.device), splits.diff())
        keep = idx != receiver
        sender, receiver = idx[keep], receiver[keep]
        offset = (x_t[sender] - x_t[receiver]) / cfg.radius
        same = (control_group[sender] == control_group[receiver]).to(x_t.dtype)[:, None]
        edge = self.edge_encoder(torch.cat([offset, offset.norm(dim=1, keepdim=True), same,
                                            (v_t[sender] - v_t[receiver]) / cfg.radius], 1))
        h = self.node_encoder(input_features(control, self.model_config, control_group, (len(offsets) - 1) * m))
        counts = torch.bincount(control_group, minlength=int(control_group.max()) + 1).clamp_min(1).to(h.dtype)
        for message, update, root in zip(self.message, self.update, self.root):
            effect = message(torch.cat([h[receiver], h[sender], edge], 1))
            incoming = torch.zeros_like(h).index_add(0, receiver, effect)
            h = h + update(torch.cat([h, incoming], 1))
            # Object root node: mean of its particles, broadcast back (leaf -> root -> leaf).
            pooled = torch.zeros(len(counts), h.shape[1], dtype=h.dtype, device=h.device).index_add(0, control_group, h)
            h = h + root(pooled / counts[:, None])[control_group]
        predicted = predicted_positions(control, self.decoder(h), control_group, len(counts), self.model_config)
        R, t = ops.fit_rigid(x_t, predicted, control_group, len(counts))
        fitted = torch.einsum("pij,pj->pi", R[control_group], x_t) + t[control_group]
        return self._skin(positions[2], group, x_t, fitted, control_group, R), R[group]

    def _skin(self, dense, group, control, moved, control_group, R) -> torch.Tensor:
        """Linear-blend skinning: each Gaussian follows its nearest control particles of the same object, each
        carrying its own motion (rotate about the particle with the object, move with the particle)."""
        order = torch.argsort(group, stable=True)
        sorted_group = group[order]
        num_groups = len(R)
        dense_offsets = torch.zeros(num_groups + 1, dtype=torch.int64, device=dense.device)
        dense_offsets[1:] = torch.cumsum(torch.bincount(sorted_group, minlength=num_groups), 0)
        control_offsets = torch.zeros(num_groups + 1, dtype=torch.int64, device=dense.device)
        control_offsets[1:] = torch.cumsum(torch.bincount(control_group, minlength=num_groups), 0)
        query = dense[order]
        idx, d2 = ops.knn(control.detach(), self.config.skin_k, 4 * self.config.grid_size, offsets=control_offsets,
                          queries=query.detach(), query_offsets=dense_offsets)
        found = idx >= 0
        # Every Gaussian's own cell is among its controls' cells, so at least one is found within the radius.
        w = torch.where(found, 1.0 / (d2.clamp_min(0).sqrt() + 1e-3), torch.zeros_like(d2)).to(dense.dtype)
        w = w / w.sum(1, keepdim=True).clamp_min(1e-12)
        j = idx.clamp_min(0)
        rotation = R[sorted_group]  # (N, 3, 3): a rigid object's particles share its rotation
        local = query[:, None, :] - control[j]  # (N, k, 3)
        carried = torch.einsum("nij,nkj->nki", rotation, local) + moved[j]
        out = torch.empty_like(dense)
        out[order] = (w[..., None] * carried).sum(1)
        return out
