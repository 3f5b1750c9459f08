"""Object / Relational PointConv layers and the interaction block (paper eq. 11)."""

from __future__ import annotations

import torch
from torch import nn

from .. import ops
from .hierarchy import Neighbours

__all__ = ["PointConv", "InteractionBlock"]


class PointConv(nn.Module):
    """y_0 = W_l vec( sum_i m_i0 h(p_i - p_0) x_i^T / sum_i m_i0 ).

    ``kind`` picks the mask: "object" (m = w_i . w_0), "relational" (m = 1 - w_i . w_0)
    or "all" (m = 1, the non-object-centric ablation).
    """

    def __init__(self, c_in: int, c_out: int, c_mid: int, hidden: int, kind: str):
        super().__init__()
        if kind not in ("object", "relational", "all"):
            raise ValueError(f"kind: expected 'object', 'relational' or 'all', got {kind!r}")
        self.kind = kind
        self.kernel = nn.Sequential(nn.Linear(3, hidden), nn.GELU(), nn.Linear(hidden, c_mid))
        self.linear = nn.Linear(c_in * c_mid, c_out)

    def forward(self, x: torch.Tensor, nb: Neighbours) -> torch.Tensor:
        if self.kind == "object":
            m = nb.same_object
        elif self.kind == "relational":
            m = 1.0 - nb.same_object
        else:
            m = torch.ones_like(nb.same_object)
        w = self.kernel(nb.rel).view(*nb.idx.shape, -1)  # 2-D through the MLP: no reshapes per layer
        return self.linear(ops.masked_pointconv_aggregate(x, w, nb.idx, m.to(x.dtype)))


class InteractionBlock(nn.Module):
    """An object conv (may change resolution) then a relational conv at the output resolution.

    Each conv is followed by LayerNorm and GELU; the relational conv is a residual
    refinement, and the block is residual when it keeps resolution and width.
    """

    def __init__(self, c_in: int, c_out: int, c_mid: int, hidden: int, relational: bool, object_centric: bool,
                 residual: bool):
        super().__init__()
        self.object_conv = PointConv(c_in, c_out, c_mid, hidden, "object" if object_centric else "all")
        self.object_norm = nn.LayerNorm(c_out)
        self.relational_conv = None
        if relational and object_centric:
            self.relational_conv = PointConv(c_out, c_out, c_mid, hidden, "relational")
            self.relational_norm = nn.LayerNorm(c_out)
        self.residual = residual
        self.act = nn.GELU()

    def forward(self, x: torch.Tensor, object_nb: Neighbours, relational_nb: Neighbours) -> torch.Tensor:
        h = self.act(self.object_norm(self.object_conv(x, object_nb)))
        if self.relational_conv is not None:
            h = h + self.act(self.relational_norm(self.relational_conv(h, relational_nb)))
        return h + x if self.residual else h
