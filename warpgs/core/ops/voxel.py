"""Grid pooling over the Warp kernels in ``warpgs.kernels.voxel``: :func:`voxel_clusters` (one cluster
per occupied (group, cell)), :func:`voxel_pool` (the mean over each cluster) and :func:`voxel_unpool`
(its rows back to the points), both differentiable. Their torch twins: ``warpgs.kernels.reference.voxel_*``.
"""

from __future__ import annotations

import math

import torch
import warp as wp

from ...kernels import voxel
from ...kernels.launch import launch
from ...utils.bridge import kernel_arg, torch_stream, typed_kernel
from ...utils.checks import check_int, check_tensor, checked_range
from ._common import FLOATS

__all__ = ["voxel_clusters", "voxel_pool", "voxel_unpool"]


def voxel_clusters(points, cell_size: float, groups=None, capacity: int | None = None):
    """Assign every point to its occupied voxel cell, one cluster per (group, cell).

    Args:
        points: (N, 3) float [m].
        cell_size: voxel edge [m], > 0 (the U-Net uses 0.02 and 0.05).
        groups: optional (N,) int64 in [0, 2^15), e.g. ``scene * M + object`` so
            cells never mix scenes or objects. With ``capacity``, group -1 marks a point
            that joins no cluster.
        capacity: None, or the number of clusters to keep (>= 1): then nothing is read back
            to the host (the shapes do not depend on the data, so the call can be captured
            in a CUDA graph), and the clusters past ``capacity`` and the group -1 points all
            go to cluster ``capacity``, a row the caller drops.

    Returns:
        cluster: (N,) int64 cluster of every point, clusters ordered by (group, cell).
        num_clusters: int; with ``capacity`` a 0-d int64 tensor on the points' device, the
            number of (group, cell) clusters, which exceeds ``capacity`` where some were dropped.
    """
    points = check_tensor("points", points, (None, 3), dtypes=FLOATS)
    if not (isinstance(cell_size, (int, float)) and math.isfinite(cell_size) and cell_size > 0):
        raise ValueError(f"cell_size: expected a finite number > 0, got {cell_size!r}")
    capacity = check_int("capacity", capacity, allow_none=True)
    n = len(points)
    if groups is None:
        groups = torch.zeros(n, dtype=torch.int64, device=points.device)
    groups = check_tensor("groups", groups, (n,), dtypes=(torch.int64,), device=points.device)
    if n == 0:
        cluster = torch.zeros(0, dtype=torch.int64, device=points.device)
        return cluster, (0 if capacity is None else torch.zeros((), dtype=torch.int64, device=points.device))
    half = 1 << (voxel.CELL_BITS - 1)
    span = checked_range(groups)
    lowest = 0 if capacity is None else -1
    if span and (span[0] < lowest or span[1] >= half):
        raise ValueError(f"groups: expected values in [{lowest}, {half}), got {span[0]}..{span[1]}")
    keys = torch.empty(n, dtype=torch.int64, device=points.device)
    pts = points.detach().contiguous()
    bounds = None if capacity is not None else torch.stack(torch.aminmax(pts))
    with torch_stream(points.device) as wd:
        launch(typed_kernel(voxel.voxel_keys_kernel, pts.dtype), dim=n,
               inputs={"points": kernel_arg(pts), "groups": kernel_arg(groups.contiguous()),
                       "cell_size": float(cell_size)},
               outputs={"keys": kernel_arg(keys)}, device=wd)
    # Clusters from one sort: a new cluster starts wherever the sorted key changes.
    sorted_keys, order = torch.sort(keys)
    starts = torch.ones(n, dtype=torch.int64, device=points.device)
    starts[1:] = sorted_keys[1:] != sorted_keys[:-1]
    rank = starts.cumsum(0) - 1
    cluster = torch.empty_like(rank).scatter_(0, order, rank)
    if capacity is not None:
        excluded = groups < 0
        num_clusters = rank[-1] + 1 - (sorted_keys[-1] == voxel.EXCLUDED_KEY).long()
        return torch.where(excluded, capacity, cluster.clamp_max(capacity)), num_clusters
    # One host read, which waits for the device anyway: out-of-range keys are refused here,
    # before anyone sees the clusters.
    low, high, last = torch.cat([bounds.double(), rank[-1:].double()]).tolist()
    lo, hi = math.floor(low / cell_size), math.floor(high / cell_size)
    if lo < -half or hi >= half:
        raise ValueError(f"points: span cells {lo}..{hi} at cell_size {cell_size}, more than the {2 * half} "
                         f"cells per axis a voxel key holds")
    return cluster, int(last) + 1


def _segment_rows(kernel: wp.Kernel, values: torch.Tensor, segment: torch.Tensor, out: torch.Tensor,
                  dim: torch.Size) -> torch.Tensor:
    """``out`` after ``kernel``, one of voxel's row kernels (values, segment -> out), over ``dim``."""
    if math.prod(dim):
        with torch_stream(values.device) as wd:
            launch(typed_kernel(kernel, values.dtype), dim=dim,
                   inputs={"values": kernel_arg(values), "segment": kernel_arg(segment)},
                   outputs={"out": kernel_arg(out)}, device=wd)
    return out


def _scatter_add(values: torch.Tensor, segment: torch.Tensor, num_segments: int) -> torch.Tensor:
    out = torch.zeros(num_segments, values.shape[1], dtype=values.dtype, device=values.device)
    return _segment_rows(voxel.scatter_add_kernel, values, segment, out, values.shape)


def _gather_rows(values: torch.Tensor, segment: torch.Tensor) -> torch.Tensor:
    out = torch.empty(len(segment), values.shape[1], dtype=values.dtype, device=values.device)
    return _segment_rows(voxel.gather_rows_kernel, values, segment, out, out.shape)


class _VoxelPool(torch.autograd.Function):
    @staticmethod
    def forward(ctx, values, cluster, num_clusters):
        # A fixed-size scatter, not bincount (which reads the largest value on the host).
        counts = torch.zeros(num_clusters, dtype=values.dtype, device=values.device).index_add_(
            0, cluster, torch.ones(len(cluster), dtype=values.dtype, device=values.device)).clamp_min(1)
        ctx.save_for_backward(cluster, counts)
        return _scatter_add(values.contiguous(), cluster, num_clusters) / counts[:, None]

    @staticmethod
    def backward(ctx, grad):
        cluster, counts = ctx.saved_tensors
        return _gather_rows((grad / counts[:, None]).contiguous(), cluster), None, None


class _VoxelUnpool(torch.autograd.Function):
    @staticmethod
    def forward(ctx, coarse, cluster):
        ctx.save_for_backward(cluster)
        ctx.num_clusters = len(coarse)
        return _gather_rows(coarse.contiguous(), cluster)

    @staticmethod
    def backward(ctx, grad):
        (cluster,) = ctx.saved_tensors
        return _scatter_add(grad.contiguous(), cluster, ctx.num_clusters), None


def _check_cluster(cluster, n: int, num_clusters: int, device) -> torch.Tensor:
    cluster = check_tensor("cluster", cluster, (n,), dtypes=(torch.int64,), device=device)
    span = checked_range(cluster)
    if span and (span[0] < 0 or span[1] >= num_clusters):
        raise ValueError(f"cluster: values must lie in [0, num_clusters={num_clusters})")
    return cluster.contiguous()


def voxel_pool(values, cluster, num_clusters: int) -> torch.Tensor:
    """Mean of ``values`` (N, C) over each cluster -> (num_clusters, C); differentiable."""
    values = check_tensor("values", values, (None, None), dtypes=FLOATS)
    cluster = _check_cluster(cluster, len(values), num_clusters, values.device)
    return _VoxelPool.apply(values, cluster, int(num_clusters))


def voxel_unpool(coarse, cluster) -> torch.Tensor:
    """Copy each cluster's row of ``coarse`` (S, C) back to its points -> (N, C); differentiable."""
    coarse = check_tensor("coarse", coarse, (None, None), dtypes=FLOATS)
    cluster = check_tensor("cluster", cluster, (None,), dtypes=(torch.int64,), device=coarse.device)
    cluster = _check_cluster(cluster, len(cluster), len(coarse), coarse.device)
    return _VoxelUnpool.apply(coarse, cluster)
