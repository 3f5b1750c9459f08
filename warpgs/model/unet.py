"""The object-centric U-Net of the paper's supplementary table ("U-Net Architecture")."""

from __future__ import annotations

import torch
from torch import nn

from .config import ModelConfig
from .hierarchy import Hierarchy
from .layers import InteractionBlock

__all__ = ["UNet"]

# (object-conv query level, source level, relational conv on?) of blocks 1..8; 0 dense, 1 = 2 cm, 2 = 5 cm.
_BLOCKS = ((0, 0, True), (1, 0, True), (2, 1, True), (2, 2, True), (2, 2, True), (1, 2, True), (0, 1, True),
           (0, 0, False))


class UNet(nn.Module):
    """Input MLP 8 -> 32; encoder 32 (dense), 64 (2 cm), 128 (5 cm); bottleneck 2 x 128;
    decoder 64 (2 cm), 32 (dense), 32 (dense, no relational conv); head 32 -> out_dim.

    Decoder blocks add the encoder output of the same level (additive skips).
    """

    def __init__(self, config: ModelConfig, out_dim: int):
        super().__init__()
        c0, c1, c2 = config.widths
        width = (c0, c1, c2)
        self.input = nn.Sequential(nn.Linear(8, c0), nn.GELU(), nn.Linear(c0, c0))
        self.blocks = nn.ModuleList()
        prev = c0
        for q, s, rel in _BLOCKS:
            out = width[q]
            self.blocks.append(InteractionBlock(prev, out, config.c_mid, config.kernel_hidden, rel,
                                                config.object_centric, residual=(q == s and prev == out)))
            prev = out
        self.head = nn.Sequential(nn.Linear(c0, c0), nn.GELU(), nn.Linear(c0, out_dim))

    def forward(self, features: torch.Tensor, hierarchy: Hierarchy) -> torch.Tensor:
        nb = hierarchy.neighbours
        x = self.input(features)
        skips = {}
        for i, (block, (q, s, _)) in enumerate(zip(self.blocks, _BLOCKS)):
            x = block(x, nb[(q, s)], nb[(q, q)])
            if i < 3:
                skips[q] = x  # encoder outputs at the dense, 2 cm and 5 cm levels
            elif i in (5, 6):
                x = x + skips[q]
        return self.head(x)
