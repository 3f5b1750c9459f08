"""StepPlan: the fixed shapes of a step that reads nothing back to the host (``DynamicsModel.plan``)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["StepPlan"]


@dataclass
class StepPlan:
    """What a step with fixed shapes needs (see :meth:`DynamicsModel.plan`): with it,
    :meth:`DynamicsModel.forward` reads nothing back to the host, so it can be captured in a
    CUDA graph. Inputs that would be refused with an error are instead recorded in ``flags``.

    num_objects: width M of the ID vectors (a hard id outside [0, M) sets a flag).
    capacities: rows of the 2 cm and 5 cm levels; clusters past them are dropped (and flagged).
    knn_stages: the search stages of every level pair.
    offsets: (B+1,) scene boundaries for inputs given without offsets.
    flags: () int32 on the device, an OR of the ``FLAG_*`` bits over the steps run with the
        plan since it was last zeroed.
    """

    FLAG_OVERFLOW = 1  # a coarse level had more clusters than its capacity
    FLAG_BAD_IDS = 2  # a hard id outside [0, M), or a negative / non-finite soft id
    FLAG_NON_FINITE = 4  # NaN or Inf in positions or rotations
    FLAG_OUT_OF_GRID = 8  # a position beyond the cells a voxel key holds

    num_objects: int
    capacities: tuple[int, ...]
    knn_stages: dict
    offsets: torch.Tensor
    flags: torch.Tensor

    def problems(self, flags: int) -> list[str]:
        """What the bits of ``flags`` (an int read from ``self.flags``) say, in words."""
        words = {self.FLAG_OVERFLOW: f"a voxel level overflowed its capacity {self.capacities}",
                 self.FLAG_BAD_IDS: f"object ids outside [0, {self.num_objects}) (hard) "
                                    "or negative / non-finite (soft)",
                 self.FLAG_NON_FINITE: "NaN or Inf in positions or rotations",
                 self.FLAG_OUT_OF_GRID: "positions beyond the voxel grid's reach"}
        return [text for bit, text in words.items() if flags & bit]
