"""The released code's residual bottleneck blocks (``ModelConfig.block="bottleneck"``).

Per the authors' release (facts read from it; docs/architecture.md lists them):
an object conv takes its input through a unary layer (Linear + BatchNorm +
LeakyReLU 0.2) to a quarter of its output width, concatenates a positional
encoding of each neighbour's relative position (same-level and downsampling
convs), aggregates with a kernel MLP whose every layer is Linear + BatchNorm +
ReLU, maps back up with Linear + BatchNorm and adds a shortcut: the input itself
on one level, the max over the neighbours' input features across levels. The
upsampling conv works at full width, without the positional encoding, and adds
the encoder's skip features through a Linear + BatchNorm. The relational conv
refines at a quarter width and, at a point with no neighbour but itself, gives
its shortcut only (``ModelConfig.isolated_relational_shortcut``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import ModelConfig
from .hierarchy import Neighbours
from .layers import conv_mask, has_company, mask_normaliser, masked_sum, mlp

__all__ = ["BottleneckBlock", "ObjectBottleneck", "UpsamplingBottleneck", "RelationalBottleneck"]

SLOPE = 0.2  # LeakyReLU slope of the blocks (and the input MLP)
SKIP_SLOPE = 0.01  # LeakyReLU slope after the decoder's skip (torch's default, as released)
MAX_ENCODING = 32  # the positional encoding's width: a quarter of the output width, at most this


def linear_bn(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(c_in, c_out), nn.BatchNorm1d(c_out))


def unary(c_in: int, c_out: int) -> nn.Module:
    """Linear + BatchNorm + LeakyReLU 0.2 (nothing where the widths already agree)."""
    if c_in == c_out:
        return nn.Identity()
    return nn.Sequential(linear_bn(c_in, c_out), nn.LeakyReLU(SLOPE))


def kernel_net(config: ModelConfig) -> nn.Sequential:
    """The kernel MLP h: 3 -> kernel_hidden -> c_mid, every layer Linear + BatchNorm + ReLU."""
    return mlp((3, *config.kernel_hidden, config.c_mid), nn.ReLU, batch_norm=True, activate_last=True)


def neighbour_max(x: torch.Tensor, nb: Neighbours) -> torch.Tensor:
    """(Q, C): the max of ``x`` (P, C) over each query's neighbours (0 for a query without any)."""
    gathered = x.index_select(0, nb.idx.clamp_min(0).flatten()).view(*nb.idx.shape, -1)
    top = gathered.masked_fill(nb.valid[..., None] == 0, float("-inf")).amax(1)
    return torch.where(nb.valid.amax(1, keepdim=True) > 0, top, torch.zeros_like(top))


class ObjectBottleneck(nn.Module):
    """Object conv on one level (``across_levels`` False) or from a finer level to a coarser one."""

    def __init__(self, c_in: int, c_out: int, across_levels: bool, config: ModelConfig):
        super().__init__()
        narrow = c_out // 4
        encoding = min(narrow, MAX_ENCODING)
        self.kind = "object" if config.object_centric else "all"
        self.plus_one = config.normaliser == "mask_sum_plus_one"
        self.across_levels = across_levels
        self.unary_in = unary(c_in, narrow)
        self.position_encoding = mlp((3, narrow, encoding), nn.ReLU, batch_norm=True, activate_last=True)
        self.kernel = kernel_net(config)
        self.linear = linear_bn((narrow + encoding) * config.c_mid, narrow)
        self.unary_out = linear_bn(narrow, c_out)
        self.shortcut = nn.Identity() if c_in == c_out else linear_bn(c_in, c_out)

    def forward(self, x: torch.Tensor, nb: Neighbours) -> torch.Tensor:
        m = conv_mask(self.kind, nb)
        w = self.kernel(nb.rel).view(*nb.idx.shape, -1)
        features = masked_sum(self.unary_in(x), w, nb, m, self.plus_one)
        # The encoding belongs to each (query, neighbour) pair, not to a source point, so its
        # masked sum is a batched product here rather than the fused gather.
        encoding = self.position_encoding(nb.rel).view(*nb.idx.shape, -1)
        weighted = encoding * (m * nb.valid)[..., None]
        encoded = (weighted.transpose(1, 2) @ w).flatten(1) / mask_normaliser(m, nb, self.plus_one)
        h = self.unary_out(F.leaky_relu(self.linear(torch.cat([features, encoded], 1)), SLOPE))
        shortcut = neighbour_max(x, nb) if self.across_levels else x
        return F.leaky_relu(h + self.shortcut(shortcut), SLOPE)


class UpsamplingBottleneck(nn.Module):
    """Object conv from a coarser level to a finer one, which also takes the encoder's skip features."""

    def __init__(self, c_in: int, c_out: int, config: ModelConfig):
        super().__init__()
        self.kind = "object" if config.object_centric else "all"
        self.plus_one = config.normaliser == "mask_sum_plus_one"
        self.unary_in = unary(c_in, c_out)
        self.kernel = kernel_net(config)
        self.linear = linear_bn(c_out * config.c_mid, c_out)
        self.shortcut = nn.Identity() if c_in == c_out else linear_bn(c_in, c_out)
        self.skip = linear_bn(c_out, c_out)

    def forward(self, x: torch.Tensor, nb: Neighbours, skip: torch.Tensor) -> torch.Tensor:
        w = self.kernel(nb.rel).view(*nb.idx.shape, -1)
        h = F.leaky_relu(self.linear(masked_sum(self.unary_in(x), w, nb, conv_mask(self.kind, nb), self.plus_one)),
                         SLOPE)
        h = F.leaky_relu(h + self.shortcut(neighbour_max(x, nb)), SLOPE)
        return F.leaky_relu(h + self.skip(skip), SKIP_SLOPE)


class RelationalBottleneck(nn.Module):
    """Relational conv on one level, width kept."""

    def __init__(self, width: int, config: ModelConfig):
        super().__init__()
        narrow = width // 4
        self.plus_one = config.normaliser == "mask_sum_plus_one"
        self.isolated_shortcut = config.isolated_relational_shortcut
        self.unary_in = unary(width, narrow)
        self.kernel = kernel_net(config)
        self.linear = linear_bn(narrow * config.c_mid, narrow)
        self.unary_out = linear_bn(narrow, width)

    def forward(self, x: torch.Tensor, nb: Neighbours) -> torch.Tensor:
        w = self.kernel(nb.rel).view(*nb.idx.shape, -1)
        h = masked_sum(self.unary_in(x), w, nb, conv_mask("relational", nb), self.plus_one)
        out = F.leaky_relu(self.unary_out(F.leaky_relu(self.linear(h), SLOPE)) + x, SLOPE)
        return torch.where(has_company(nb), out, x) if self.isolated_shortcut else out


class BottleneckBlock(nn.Module):
    """An object bottleneck from level ``source`` to level ``query``, then (``relational``) a
    relational bottleneck at ``query``; upsampling blocks take the encoder's skip features."""

    def __init__(self, c_in: int, c_out: int, query: int, source: int, relational: bool, config: ModelConfig):
        super().__init__()
        self.upsampling = query < source
        if self.upsampling:
            self.object_conv = UpsamplingBottleneck(c_in, c_out, config)
        else:
            self.object_conv = ObjectBottleneck(c_in, c_out, query > source, config)
        self.relational_conv = RelationalBottleneck(c_out, config) if relational and config.object_centric else None

    def forward(self, x: torch.Tensor, object_nb: Neighbours, relational_nb: Neighbours,
                skip: torch.Tensor | None = None) -> torch.Tensor:
        h = self.object_conv(x, object_nb, skip) if self.upsampling else self.object_conv(x, object_nb)
        return h if self.relational_conv is None else self.relational_conv(h, relational_nb)
