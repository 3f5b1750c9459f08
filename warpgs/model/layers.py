"""Object / Relational PointConv layers and the interaction block (paper eq. 11).

The block here is warpgs's own (``ModelConfig.block="conv_norm"``); ``bottleneck.py``
holds the released code's residual bottleneck blocks. Both share the mask, the
normaliser and the kernel MLP below.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import nn

from ..core import ops
from .config import ModelConfig
from .hierarchy import Neighbours

__all__ = ["PointConv", "InteractionBlock", "mlp", "conv_mask", "masked_sum", "mask_normaliser"]

MASK_EPS = 1e-6  # floor of the "mask_sum" normaliser: an all-zero mask row gives zeros
KINDS = ("object", "relational", "all")


def mlp(widths: Sequence[int], activation: Callable[[], nn.Module], batch_norm: bool = False,
        activate_last: bool = False) -> nn.Sequential:
    """Linear layers widths[0] -> ... -> widths[-1], each followed by a BatchNorm (``batch_norm``)
    and, but for the last unless ``activate_last``, by ``activation()``."""
    layers: list[nn.Module] = []
    for i, (c_in, c_out) in enumerate(zip(widths[:-1], widths[1:])):
        layers.append(nn.Linear(c_in, c_out))
        if batch_norm:
            layers.append(nn.BatchNorm1d(c_out))
        if activate_last or i < len(widths) - 2:
            layers.append(activation())
    return nn.Sequential(*layers)


def conv_mask(kind: str, nb: Neighbours) -> torch.Tensor:
    """(Q, K) masks: s(w_i, w_0) ("object"), 1 - s(w_i, w_0) ("relational") or 1 ("all")."""
    if kind == "object":
        return nb.same_object
    if kind == "relational":
        return 1.0 - nb.same_object
    return torch.ones_like(nb.same_object)


def mask_normaliser(m: torch.Tensor, nb: Neighbours, plus_one: bool) -> torch.Tensor:
    """(Q, 1): sum_k m + 1 (``plus_one``) or max(sum_k m, eps), over the real neighbours."""
    total = (m * nb.valid).sum(1, keepdim=True)
    return total + 1.0 if plus_one else total.clamp_min(MASK_EPS)


def masked_sum(x: torch.Tensor, w: torch.Tensor, nb: Neighbours, m: torch.Tensor, plus_one: bool) -> torch.Tensor:
    """(Q, Cin * Cmid): sum_k m x_i w_i over the neighbours, divided by ``mask_normaliser``.

    The fused op divides by max(sum m, eps); "sum m + 1" rescales its result in torch, so the
    kernel and its backward stay as they are.
    """
    out = ops.masked_pointconv_aggregate(x, w, nb.idx, m.to(x.dtype), MASK_EPS)
    if not plus_one:
        return out
    return out * (mask_normaliser(m, nb, False) / mask_normaliser(m, nb, True)).to(x.dtype)


class PointConv(nn.Module):
    """y_0 = W_l vec( sum_i m_i0 h(p_i - p_0) x_i^T / N ), N = max(sum_i m_i0, eps) or sum_i m_i0 + 1.

    ``kind`` picks the mask: "object" (m = s(w_i, w_0)), "relational" (m = 1 - s(w_i, w_0))
    or "all" (m = 1, the non-object-centric ablation); ``hidden`` are the kernel MLP's
    hidden widths.
    """

    def __init__(self, c_in: int, c_out: int, c_mid: int, hidden: Sequence[int], kind: str,
                 plus_one: bool = False):
        super().__init__()
        if kind not in KINDS:
            raise ValueError(f"kind: expected one of {KINDS}, got {kind!r}")
        self.kind = kind
        self.plus_one = plus_one
        self.kernel = mlp((3, *hidden, c_mid), nn.GELU)
        self.linear = nn.Linear(c_in * c_mid, c_out)

    def forward(self, x: torch.Tensor, nb: Neighbours) -> torch.Tensor:
        w = self.kernel(nb.rel).view(*nb.idx.shape, -1)  # 2-D through the MLP: no reshapes per layer
        return self.linear(masked_sum(x, w, nb, conv_mask(self.kind, nb), self.plus_one))


def has_company(nb: Neighbours) -> torch.Tensor:
    """(Q, 1) bool: the query has more than one neighbour in reach (itself and another)."""
    return nb.valid.sum(1, keepdim=True) > 1


class InteractionBlock(nn.Module):
    """An object conv (may change resolution) then a relational conv at the output resolution.

    Each conv is followed by LayerNorm and GELU; the relational conv is a residual
    refinement (skipped at points with no neighbour but themselves where
    ``config.isolated_relational_shortcut``), the block is residual when ``residual``,
    and a decoder block adds the encoder's ``skip`` features last.
    """

    def __init__(self, c_in: int, c_out: int, relational: bool, residual: bool, config: ModelConfig):
        super().__init__()
        plus_one = config.normaliser == "mask_sum_plus_one"
        hidden = config.kernel_hidden
        self.object_conv = PointConv(c_in, c_out, config.c_mid, hidden, "object" if config.object_centric else "all",
                                     plus_one)
        self.object_norm = nn.LayerNorm(c_out)
        self.relational_conv = None
        if relational and config.object_centric:
            self.relational_conv = PointConv(c_out, c_out, config.c_mid, hidden, "relational", plus_one)
            self.relational_norm = nn.LayerNorm(c_out)
        self.isolated_shortcut = config.isolated_relational_shortcut
        self.residual = residual
        self.act = nn.GELU()

    def forward(self, x: torch.Tensor, object_nb: Neighbours, relational_nb: Neighbours,
                skip: torch.Tensor | None = None) -> torch.Tensor:
        h = self.act(self.object_norm(self.object_conv(x, object_nb)))
        if self.relational_conv is not None:
            refinement = self.act(self.relational_norm(self.relational_conv(h, relational_nb)))
            if self.isolated_shortcut:
                refinement = refinement * has_company(relational_nb).to(h.dtype)
            h = h + refinement
        if self.residual:
            h = h + x
        return h if skip is None else h + skip
