"""The object-centric U-Net of the paper's supplementary table ("U-Net Architecture")."""

from __future__ import annotations

import torch
from torch import nn

from .bottleneck import SLOPE, BottleneckBlock
from .config import ModelConfig
from .hierarchy import Hierarchy
from .layers import InteractionBlock, mlp

__all__ = ["UNet"]

# (object-conv query level, source level, relational conv on?) of blocks 1..8; 0 dense, 1 = 2 cm, 2 = 5 cm.
_BLOCKS = ((0, 0, True), (1, 0, True), (2, 1, True), (2, 2, True), (2, 2, True), (1, 2, True), (0, 1, True),
           (0, 0, False))
_ENCODER = (0, 1, 2)  # blocks whose outputs are the skips of their level
_DECODER = (5, 6)  # blocks that take the skip of their level


class UNet(nn.Module):
    """Input MLP in_dim (8; 11 with the contact slip) -> 32; encoder 32 (dense), 64 (2 cm), 128 (5 cm);
    bottleneck 2 x 128; decoder 64 (2 cm), 32 (dense), 32 (dense, no relational conv); head 32 ->
    head_hidden -> out_dim.

    Decoder blocks take the encoder output of the same level (``config.block`` says how).
    """

    def __init__(self, config: ModelConfig, in_dim: int, out_dim: int):
        super().__init__()
        c0, c1, c2 = config.widths
        width = (c0, c1, c2)
        bottleneck = config.block == "bottleneck"
        if bottleneck:
            self.input = mlp((in_dim, c0, c0), lambda: nn.LeakyReLU(SLOPE), batch_norm=True, activate_last=True)
        else:
            self.input = mlp((in_dim, c0, c0), nn.GELU)
        self.blocks = nn.ModuleList()
        prev = c0
        for q, s, rel in _BLOCKS:
            out = width[q]
            if bottleneck:
                self.blocks.append(BottleneckBlock(prev, out, q, s, rel, config))
            else:
                self.blocks.append(InteractionBlock(prev, out, rel, q == s and prev == out, config))
            prev = out
        self.head = mlp((c0, *config.head_hidden, out_dim), nn.LeakyReLU if bottleneck else nn.GELU)

    def forward(self, features: torch.Tensor, hierarchy: Hierarchy) -> torch.Tensor:
        nb = hierarchy.neighbours
        x = self.input(features)
        skips = {}
        for i, (block, (q, s, _)) in enumerate(zip(self.blocks, _BLOCKS)):
            x = block(x, nb[(q, s)], nb[(q, q)], skips[q] if i in _DECODER else None)
            if i in _ENCODER:
                skips[q] = x
        return self.head(x)
