"""Evaluation metrics, as the paper's evaluation computes them (docs/architecture.md, "Metrics").

- :func:`chamfer_cm`: mean nearest-neighbour distance A->B plus B->A, in cm, by
  hash-grid search (never an N x N matrix).
- :func:`delta_counts` / :func:`delta_avg`: fraction of points within 5, 10 and
  20 cm of their pseudo labels, pooled over all points, averaged over thresholds.
- :func:`psnr`, :func:`ssim`: per image, images in [0, 1].
"""

from __future__ import annotations

import torch

from ..utils.checks import check_tensor
from . import ops

__all__ = ["chamfer_cm", "delta_counts", "delta_avg", "psnr", "ssim", "DELTA_THRESHOLDS"]

DELTA_THRESHOLDS = (0.05, 0.10, 0.20)  # [m]


def _nearest(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distance [m] from every point of a to its nearest point of b.

    A radius search is exact for every query that finds a point within the radius, so
    the search starts at about b's point spacing (as if b covered a surface: too small a
    start costs a few cheap rounds, too large a start scans crowded cells) and only the
    queries left without a neighbour are searched again at 4x the radius: near-linear
    time, never an all-pairs scan.
    """
    a, b = a.detach(), b.detach()
    both = torch.cat([a, b])
    bound = float((both.max(0).values - both.min(0).values).norm()) + 1e-6  # covers every pair
    extent = float((b.max(0).values - b.min(0).values).norm()) + 1e-6
    radius = min(bound, max(extent / len(b) ** 0.5, 1e-5))
    out = torch.empty(len(a), dtype=torch.float32, device=a.device)
    todo = torch.arange(len(a), device=a.device)
    while len(todo):
        _, d2 = ops.knn(b, 1, radius, queries=a[todo])
        found = torch.isfinite(d2[:, 0])
        out[todo[found]] = d2[found, 0].sqrt()
        todo = todo[~found]
        radius = min(4 * radius, bound) if radius < bound else 2 * radius  # bound is reached, then all are found
    return out


def chamfer_cm(a, b) -> float:
    """Chamfer distance between point sets a (N, 3) and b (M, 3) [m], returned in cm."""
    a = check_tensor("a", a, (None, 3))
    b = check_tensor("b", b, (None, 3), dtypes=(a.dtype,), device=a.device)
    if not len(a) or not len(b):
        raise ValueError("a, b: Chamfer distance needs two non-empty point sets")
    return float(100.0 * (_nearest(a, b).mean() + _nearest(b, a).mean()))


def delta_counts(pred, target, thresholds=DELTA_THRESHOLDS) -> torch.Tensor:
    """Number of points within each threshold [m] of their target, (T,), for pooling over scenes."""
    pred = check_tensor("pred", pred, (None, 3))
    target = check_tensor("target", target, tuple(pred.shape), dtypes=(pred.dtype,), device=pred.device)
    err = (pred - target).norm(dim=1)
    return torch.stack([(err <= t).sum() for t in thresholds])


def delta_avg(counts: torch.Tensor, total: int) -> float:
    """delta_avg in percent from pooled :func:`delta_counts` over ``total`` points."""
    if total <= 0:
        raise ValueError("total: expected > 0 points")
    return float(100.0 * counts.double().mean() / total)


def psnr(image, reference) -> torch.Tensor:
    """PSNR [dB] of each (..., H, W, 3) image in [0, 1] against its reference."""
    image = check_tensor("image", image, (None,) * image.ndim)
    mse = ((image - reference) ** 2).flatten(-3).mean(-1)
    return 10.0 * torch.log10(1.0 / mse.clamp_min(1e-12))


def ssim(image, reference) -> torch.Tensor:
    """SSIM (Gaussian window 11, sigma 1.5; Wang et al. 2004) of each (N, H, W, 3) image in [0, 1]."""
    from pytorch_msssim import ssim as _ssim

    image = check_tensor("image", image, (None, None, None, 3))
    reference = check_tensor("reference", reference, tuple(image.shape), dtypes=(image.dtype,))
    # On CUDA in float64: its variances are E[x^2] - mu^2 of filtered images, and there float32
    # convolutions may run in TF32 (cuDNN's default), which that difference does not survive. The CPU's
    # float32 convolutions are exact float32 (and float64 cost the default run ~25 s).
    dtype = torch.float64 if image.is_cuda else image.dtype
    image, reference = image.to(dtype).permute(0, 3, 1, 2), reference.to(dtype).permute(0, 3, 1, 2)
    return _ssim(image, reference, data_range=1.0, size_average=False).to(torch.float32)
