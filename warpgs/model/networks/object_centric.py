"""The paper's network ("warpgs"): the object-centric U-Net on the dense Gaussians, then per-object
pose fitting or a per-Gaussian 6D rotation head."""

from __future__ import annotations

import torch

from ...core import ops
from ...core.gaussians import scene_index
from ..config import ModelConfig
from ..hierarchy import PAIRS, build_hierarchy
from ..rotations import rotation_6d_to_matrix
from ..unet import UNet
from . import DynamicsNetwork, input_features, input_width, predicted_positions, register_network, start_at_prior

__all__ = ["KNN_REPLAN_STEPS", "ObjectCentricNetwork"]

KNN_REPLAN_STEPS = 64  # steps a knn search plan is reused before it is made afresh


# A UNet subclass, not a wrapper around one, so the weights keep the keys of the checkpoints
# saved before networks had an interface (net.input.*, net.blocks.*, net.head.*).
@register_network("warpgs")
class ObjectCentricNetwork(UNet, DynamicsNetwork):
    """The U-Net's output is a normalised motion (+ a 6D rotation offset without pose fitting)."""

    plans_fixed_shapes = True

    def __init__(self, config: ModelConfig):
        # Rotation from a per-Gaussian 6D head wherever it is not given by pose fitting.
        rotation_head = not config.pose_fitting
        super().__init__(config, input_width(config), 3 + (6 if rotation_head else 0))
        self.config = config
        self.rotation_head = rotation_head
        # The 6D rotation head predicts an offset from the identity; a buffer, so a step makes no
        # host-to-device copy (not saved: checkpoints are unchanged).
        self.register_buffer("_identity_6d", torch.tensor([1.0, 0, 0, 0, 1.0, 0]), persistent=False)
        start_at_prior(self.head, config)
        # knn search stages per level pair, reused for KNN_REPLAN_STEPS steps: each plan costs a
        # host read, and any plan gives the same neighbours (only speed depends on it).
        self._knn_stages: dict = {}
        self._knn_plan_steps = 0

    def forward(self, positions, object_ids, membership, offsets, plan=None):
        cfg = self.config
        x_t = positions[2]
        if plan is None:
            if self._knn_plan_steps % KNN_REPLAN_STEPS == 0:
                self._knn_stages.clear()
            self._knn_plan_steps += 1
            hierarchy = build_hierarchy(x_t, membership, offsets, cfg, self._knn_stages, training=self.training)
        else:
            hierarchy = build_hierarchy(x_t, membership, offsets, cfg, plan.knn_stages, plan.capacities,
                                        self.training)
            overflow = torch.stack([count > cap for count, cap in zip(hierarchy.counts, plan.capacities)]).any()
            plan.flags.bitwise_or_(overflow.int() * plan.FLAG_OVERFLOW)
        num_scenes, m = len(offsets) - 1, membership.shape[1]
        own = scene_index(offsets, len(x_t)) * m + membership.argmax(1)  # each Gaussian's (scene, object)
        out = super().forward(input_features(positions, cfg, own, num_scenes * m), hierarchy)
        predicted = predicted_positions(positions, out[:, :3], own, num_scenes * m, cfg)
        if cfg.pose_fitting:
            hard = object_ids.ndim == 1 or cfg.rigid_fit_ids == "argmax"
            return self._fit_objects(x_t, predicted, membership, offsets, own, hard)
        return predicted, rotation_6d_to_matrix(out[:, 3:] + self._identity_6d.to(out.dtype))

    def plan_levels(self, x_t, membership, offsets):
        stages: dict = {}
        hierarchy = build_hierarchy(x_t, membership, offsets, self.config, stages)
        return hierarchy.counts, {pair: stages[pair] for pair in PAIRS}

    @staticmethod
    def _fit_objects(x_t, predicted, ids, offsets, own, hard: bool):
        """Best rigid motion of every (scene, object) from the predicted one, weighted by membership.

        Each Gaussian then moves with the rigid motion of its most likely object (``own``: its
        (scene, object) number, scene * M + argmax of its ID vector). ``hard`` fits
        each Gaussian into that object only (for hard ids the same sums, without the zero
        weights; for soft ids ``ModelConfig.rigid_fit_ids="argmax"``).
        """
        num_scenes, m = len(offsets) - 1, ids.shape[1]
        if hard:
            R, t = ops.fit_rigid(x_t, predicted, own, num_scenes * m)
        else:
            # Every Gaussian enters the fit of each object with its membership as weight.
            scene = own // m
            segments = (scene[:, None] * m + torch.arange(m, device=x_t.device)).reshape(-1)
            src = x_t[:, None, :].expand(-1, m, -1).reshape(-1, 3)
            dst = predicted[:, None, :].expand(-1, m, -1).reshape(-1, 3)
            R, t = ops.fit_rigid(src, dst, segments, num_scenes * m, weights=ids.reshape(-1))
        return torch.einsum("nij,nj->ni", R[own], x_t) + t[own], R[own]
