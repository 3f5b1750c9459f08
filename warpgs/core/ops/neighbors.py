"""Torch-facing point operations over the Warp kernels in ``warpgs.kernels``.

Each op validates its inputs, launches on torch's stream, and (where it has
a gradient) is a ``torch.autograd.Function`` whose backward runs the
hand-written adjoint kernels. ``warpgs.kernels.reference`` holds the
pure-torch twins with the same signatures.

- :func:`knn`, :func:`radius_neighbors`: grouped cell-grid neighbour search (one sort per build).
- :func:`voxel_clusters`, :func:`voxel_pool`, :func:`voxel_unpool`: grid pooling.
- :func:`masked_pointconv_aggregate`: the fused masked PointConv sum (paper eq. 11).
- :func:`fit_rigid`: batched weighted Kabsch with a polar-factor gradient.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import warp as wp

from ...kernels import collectives, neighbors, pointconv, rigid, voxel
from ...kernels.launch import launch
from ...utils.bridge import kernel_arg, torch_stream, typed_kernel
from ...utils.checks import check_int, check_offsets, check_tensor, checked_range, values_trusted
from ..gaussians import scene_index

__all__ = ["knn", "knn_stages", "radius_neighbors", "voxel_clusters", "voxel_pool", "voxel_unpool",
           "masked_pointconv_aggregate", "fit_rigid"]

_FLOATS = (torch.float32, torch.float64)
# Grid buckets per axis (cells hash into them, so any extent works): at most 128 on CUDA, 64
# on CPU, where (one thread) 128^3 buckets cost 2.2 ms a build (vs 0.24 ms for 64^3) and their
# 16 MB of bounds miss the cache in every query (a 5k-Gaussian step took 506 ms there, 250 ms
# with 64^3). Small clouds (the U-Net's coarse levels) take fewer: the bounds are zeroed on
# every build, and about 8 buckets per point keep collisions (extra candidates) rare. A search
# box spans at most 10 cells per axis (knn: 2 radius / (radius / 4) + 2), so 16 buckets never
# wrap one onto itself.
_GRID_DIM_CPU = 64
_GRID_DIM_CUDA = 128
_GRID_DIM_MIN = 16


def _grid_dim(n: int, wd) -> int:
    dim = _GRID_DIM_MIN
    while dim ** 3 < 8 * n and dim < (_GRID_DIM_CPU if wd.is_cpu else _GRID_DIM_CUDA):
        dim *= 2
    return dim


@dataclass
class _CellGrid:
    """Points sorted by grid bucket (see ``neighbors``), with each bucket's range."""

    points: torch.Tensor  # (N, 4) float32, sorted: x, y, z and the group (exact below 2^24)
    order: torch.Tensor  # (N,) int64: the caller's index of each sorted point
    cell_starts: torch.Tensor  # (dim^3,) int32
    cell_ends: torch.Tensor  # (dim^3,) int32
    inv_cell: float
    dim: int

    def args(self) -> dict:
        """The search kernels' grid parameters."""
        return {"points": kernel_arg(self.points, wp.vec4), "order": kernel_arg(self.order),
                "cell_starts": kernel_arg(self.cell_starts, wp.int32),
                "cell_ends": kernel_arg(self.cell_ends, wp.int32), "inv_cell": self.inv_cell, "dim": self.dim}


def _cell_order(points: torch.Tensor, inv_cell: float, dim: int, wd):
    """Bucket keys of ``points`` (N, 4) (x, y, z, group), sorted, and the sort order."""
    keys = torch.empty(len(points), dtype=torch.int32, device=points.device)
    launch(neighbors.grid_keys_kernel, dim=len(points),
           inputs={"points": kernel_arg(points, wp.vec4), "inv_cell": inv_cell, "dim": dim},
           outputs={"keys": kernel_arg(keys, wp.int32)}, device=wd)
    return torch.sort(keys)


def _cell_grid(points: torch.Tensor, cell_size: float, wd) -> _CellGrid:
    """Sort ``points`` (N, 4) (x, y, z, group) into a grid of ``cell_size`` cells."""
    dim = _grid_dim(len(points), wd)
    inv_cell = 1.0 / float(cell_size)
    keys, order = _cell_order(points, inv_cell, dim, wd)
    starts = torch.zeros(dim ** 3, dtype=torch.int32, device=points.device)
    ends = torch.zeros(dim ** 3, dtype=torch.int32, device=points.device)
    sorted_points = torch.empty_like(points)
    launch(neighbors.grid_ranges_kernel, dim=len(points),
           inputs={"sorted_keys": kernel_arg(keys, wp.int32), "order": kernel_arg(order),
                   "points": kernel_arg(points, wp.vec4)},
           outputs={"sorted_points": kernel_arg(sorted_points, wp.vec4), "cell_starts": kernel_arg(starts, wp.int32),
                    "cell_ends": kernel_arg(ends, wp.int32)}, device=wd)
    return _CellGrid(sorted_points, order, starts, ends, inv_cell, dim)


def _check_offsets(name: str, offsets, n: int, device) -> torch.Tensor | None:
    return None if offsets is None else check_offsets(name, offsets, n, device)


KNN_RADIUS_RESOLUTION = 64  # the coordinates' float spacing must be at most radius / this, else ValueError


def _scene_origins(points: torch.Tensor, offsets: torch.Tensor | None) -> torch.Tensor:
    """(B, 3): each scene's first point (an empty scene takes any point: it has nothing to find)."""
    if offsets is None:
        return points[:1].detach()
    return points.detach()[offsets[:-1].clamp(max=len(points) - 1)]


def _check_resolution(name: str, xyz: torch.Tensor, local: torch.Tensor, radius: float) -> None:
    """ValueError where the given coordinates, or float32 ones relative to their scene, are spaced
    more coarsely than ``radius / KNN_RADIUS_RESOLUTION`` (one host read; skipped when values are trusted)."""
    if values_trusted() or xyz.numel() == 0:
        return
    far, extent = torch.stack([xyz.detach().abs().amax(), local.abs().amax()]).double().tolist()
    finest = radius / KNN_RADIUS_RESOLUTION
    spacing = torch.finfo(xyz.dtype).eps * far
    if spacing > finest:
        raise ValueError(f"{name}: {xyz.dtype} coordinates {far:.3g} m from the origin are up to {spacing:.2g} m "
                         f"apart, coarser than radius / KNN_RADIUS_RESOLUTION = {finest:.2g} m; give float64 "
                         f"coordinates or move the scene near the origin")
    spacing = torch.finfo(torch.float32).eps * extent
    if spacing > finest:
        raise ValueError(f"{name}: a scene spans {extent:.3g} m from its first point, where float32 distances "
                         f"are up to {spacing:.2g} m apart, coarser than radius / KNN_RADIUS_RESOLUTION = "
                         f"{finest:.2g} m; split the scene (offsets) or search with a larger radius")


def _with_groups(name: str, xyz: torch.Tensor, offsets: torch.Tensor | None, origins: torch.Tensor,
                 radius: float) -> torch.Tensor:
    """(N, 4) float32 x, y, z relative to the scene's origin (``origins`` (B, 3)), and the scene:
    how the search kernels take points and queries.

    The shift is made in the wider of the two dtypes, so float32 keeps the distances within a scene
    exact enough wherever the scene lies (3e7 m away, float32 coordinates are 2 m apart; relative
    to the scene, micrometres)."""
    dtype = torch.promote_types(xyz.dtype, origins.dtype)
    scene = scene_index(offsets, len(xyz), xyz.device, dtype=torch.int32)
    if offsets is None:
        local = xyz.detach().to(dtype) - origins.to(dtype)
    else:  # rows past the last scene (a plan's spare capacity, trusted) take the last origin: they find nothing
        local = xyz.detach().to(dtype) - origins.to(dtype)[scene.clamp(max=len(origins) - 1)]
    _check_resolution(name, xyz, local, radius)
    return torch.cat([local.float(), scene[:, None].float()], 1)


def _prepare_search(points, radius, offsets, queries, query_offsets):
    points = check_tensor("points", points, (None, 3), dtypes=_FLOATS)
    if points.shape[0] == 0:
        raise ValueError("points: the point set is empty")
    if not (isinstance(radius, (int, float)) and math.isfinite(radius) and radius > 0):
        raise ValueError(f"radius: expected a finite number > 0, got {radius!r}")
    offsets = _check_offsets("offsets", offsets, len(points), points.device)
    if offsets is not None and len(offsets) - 1 > neighbors.MAX_GROUPS:
        raise ValueError(f"offsets: at most {neighbors.MAX_GROUPS} scenes, got {len(offsets) - 1}")
    if queries is None:
        if query_offsets is not None:
            raise ValueError("query_offsets: given without queries")
        queries, query_offsets = points, offsets
    else:
        queries = check_tensor("queries", queries, (None, 3), dtypes=_FLOATS, device=points.device)
        query_offsets = _check_offsets("query_offsets", query_offsets, len(queries), points.device)
        if (offsets is None) != (query_offsets is None) or (
                offsets is not None and len(offsets) != len(query_offsets)):
            raise ValueError("query_offsets: must give as many scenes as offsets (both or neither)")
    # Both searched relative to the points' scene origins: the kernels' float32 resolves the
    # radius at any distance from the origin (see _with_groups).
    origins = _scene_origins(points, offsets)
    pts = _with_groups("points", points, offsets, origins, radius)
    qs = pts if queries is points and query_offsets is offsets else \
        _with_groups("queries", queries, query_offsets, origins, radius)
    return pts, qs


KNN_MAX_STAGES = 4  # knn's search radii: radius / 2^(stages-1), ..., radius (see neighbors.knn_kernel)
KNN_DENSITY_SAMPLE = 1024  # queries whose neighbour counts pick the stages
KNN_WARP_QUERIES = 65536  # below this many queries a CUDA search gives each query a warp


def _radius_search(grid: _CellGrid, qs, radius: float, wd, row_splits=None, counts=None, out_idx=None):
    """One pass of ``neighbors.radius_search_kernel``: counts (no ``out_idx``) or the CSR fill."""
    empty = torch.empty(0, dtype=torch.int64, device=qs.device)
    launch(neighbors.radius_search_kernel, dim=len(qs),
           inputs={**grid.args(), "queries": kernel_arg(qs, wp.vec4), "radius": float(radius),
                   "row_splits": kernel_arg(empty if row_splits is None else row_splits)},
           outputs={"counts": kernel_arg(empty if counts is None else counts),
                    "out_idx": kernel_arg(empty if out_idx is None else out_idx)}, device=wd)


def _knn_stages(grid: _CellGrid, qs, radius: float, k: int, wd) -> int:
    """How many search stages pay off, from the mean count within radius / 2 of a sample of queries.

    Where a query's radius / 2 holds far more than k points (dense surfaces, coarse queries into
    dense levels), the search starts at a smaller ball that still holds about 2k points on a
    surface (counts fall 4x per halving); where it holds fewer than 2k, one stage at the full
    radius is fastest (a staged search would rescan, and divergent threads wait for each other).
    """
    stride = max(1, len(qs) // KNN_DENSITY_SAMPLE)
    sample = qs[::stride].contiguous()
    counts = torch.empty(len(sample), dtype=torch.int64, device=qs.device)
    _radius_search(grid, sample, 0.5 * radius, wd, counts=counts)
    ratio = float(counts.double().mean()) / (2 * k)
    return 1 if ratio < 1 else min(KNN_MAX_STAGES, 2 + int(math.log(ratio, 4)))


def _check_k(k) -> int:
    return check_int("k", k, 1, neighbors.KNN_MAX_K, why="lists live in the thread's local arrays")


def knn(points, k: int, radius: float, offsets=None, queries=None, query_offsets=None, stages: int | None = None):
    """Exact k nearest neighbours within ``radius``, object-agnostic, scenes kept apart.

    Args:
        points: source points [m], (N, 3) float.
        k: neighbours per query, 1 .. ``KNN_MAX_K`` (32).
        radius: search radius [m], > 0.
        offsets: (B+1,) int64 scene boundaries of ``points`` for packed batches.
        queries: query points (Q, 3); defaults to ``points`` (a point is its own nearest neighbour).
        query_offsets: (B+1,) scene boundaries of ``queries``.
        stages: search stages, 1 .. ``KNN_MAX_STAGES`` (see ``neighbors.knn_kernel``). None picks
            them from a sampled density (one host read); every value gives the same result, only
            the speed differs, so a caller that searches alike clouds again may reuse
            :func:`knn_stages`'s answer and skip that read.

    Returns:
        idx: (Q, k) int64 indices into ``points``, sorted by distance (ties by index), -1 padded.
        d2: (Q, k) float32 squared distances [m^2], inf where padded.

    Distances are computed in float32 relative to each scene's first point (shifted in the
    input's dtype), so a scene searches alike anywhere: a ValueError says where the coordinates,
    or float32 ones across a scene, are spaced more coarsely than ``radius /
    KNN_RADIUS_RESOLUTION`` (float32 input ~3e7 m from the origin with a 3 cm radius: give
    float64). With ``stages`` given, and inside ``trusted_values()`` (which skips that check),
    the search reads nothing back to the host, so it can be captured in a CUDA graph.
    """
    k = _check_k(k)
    stages = check_int("stages", stages, 1, KNN_MAX_STAGES, allow_none=True)
    pts, qs = _prepare_search(points, radius, offsets, queries, query_offsets)
    idx = torch.empty(len(qs), k, dtype=torch.int64, device=pts.device)
    d2 = torch.empty(len(qs), k, dtype=torch.float32, device=pts.device)
    with torch_stream(pts.device) as wd:
        planning_grid = None
        if stages is None:
            planning_grid = _cell_grid(pts, radius, wd)
            stages = _knn_stages(planning_grid, qs, radius, k, wd)
        # Cells twice the first stage radius: that stage visits at most 2 cells per axis.
        cell = radius / 2 ** max(stages - 2, 0)
        grid = planning_grid if planning_grid is not None and cell == radius else _cell_grid(pts, cell, wd)
        # Queries in cell order, so neighbouring threads search neighbouring cells.
        if qs is pts:
            rows, sorted_queries = grid.order, grid.points
        else:
            _, rows = _cell_order(qs, grid.inv_cell, grid.dim, wd)
            sorted_queries = qs[rows]
        # A warp per query where a thread per query would leave most of the GPU idle.
        lanes = collectives.WARP_LANES if wd.is_cuda and len(qs) < KNN_WARP_QUERIES else 1
        launch(neighbors.knn_kernel, dim=(len(qs), lanes),
               inputs={**grid.args(), "queries": kernel_arg(sorted_queries, wp.vec4), "query_rows": kernel_arg(rows),
                       "radius": float(radius), "num_stages": stages, "k": k, "lanes": lanes},
               outputs={"out_idx": kernel_arg(idx), "out_d2": kernel_arg(d2)}, device=wd)
    return idx, d2


def knn_stages(points, k: int, radius: float, offsets=None, queries=None, query_offsets=None) -> int:
    """The search stages :func:`knn` would pick for these arguments (one host read)."""
    k = _check_k(k)
    pts, qs = _prepare_search(points, radius, offsets, queries, query_offsets)
    with torch_stream(pts.device) as wd:
        return _knn_stages(_cell_grid(pts, radius, wd), qs, radius, k, wd)


def radius_neighbors(points, radius: float, offsets=None, queries=None, query_offsets=None):
    """All neighbours within ``radius`` (the epsilon-ball graph), as CSR.

    Returns ``idx`` (E,) int64 indices into ``points`` and ``row_splits`` (Q+1,)
    int64: the neighbours of query q are ``idx[row_splits[q]:row_splits[q+1]]``
    (in no particular order). Arguments as in :func:`knn`.
    """
    pts, qs = _prepare_search(points, radius, offsets, queries, query_offsets)
    counts = torch.empty(len(qs), dtype=torch.int64, device=pts.device)
    with torch_stream(pts.device) as wd:
        grid = _cell_grid(pts, radius, wd)
        _radius_search(grid, qs, radius, wd, counts=counts)
        row_splits = torch.zeros(len(qs) + 1, dtype=torch.int64, device=pts.device)
        torch.cumsum(counts, 0, out=row_splits[1:])
        idx = torch.empty(int(row_splits[-1]), dtype=torch.int64, device=pts.device)
        if len(idx):
            _radius_search(grid, qs, radius, wd, row_splits=row_splits, out_idx=idx)
    return idx, row_splits


# -- voxel pooling ------------------------------------------------------------------------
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
    points = check_tensor("points", points, (None, 3), dtypes=_FLOATS)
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
    values = check_tensor("values", values, (None, None), dtypes=_FLOATS)
    cluster = _check_cluster(cluster, len(values), num_clusters, values.device)
    return _VoxelPool.apply(values, cluster, int(num_clusters))


def voxel_unpool(coarse, cluster) -> torch.Tensor:
    """Copy each cluster's row of ``coarse`` (S, C) back to its points -> (N, C); differentiable."""
    coarse = check_tensor("coarse", coarse, (None, None), dtypes=_FLOATS)
    cluster = check_tensor("cluster", cluster, (None,), dtypes=(torch.int64,), device=coarse.device)
    cluster = _check_cluster(cluster, len(cluster), len(coarse), coarse.device)
    return _VoxelUnpool.apply(coarse, cluster)


# -- masked PointConv aggregation -----------------------------------------------------------
class _MaskedAggregate(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, w, idx, m, eps):
        n, k, cmid = w.shape
        out = torch.empty(n, x.shape[1] * cmid, dtype=x.dtype, device=x.device)
        denom = torch.empty(n, dtype=x.dtype, device=x.device)
        if n:
            with torch_stream(x.device) as wd:
                launch(typed_kernel(pointconv.aggregate_forward_kernel, x.dtype), dim=(n, x.shape[1]),
                       inputs={"x": kernel_arg(x), "w": kernel_arg(w), "idx": kernel_arg(idx), "m": kernel_arg(m),
                               "eps": eps},
                       outputs={"out": kernel_arg(out), "denom": kernel_arg(denom)}, device=wd)
        ctx.save_for_backward(x, w, idx, m, out, denom)
        ctx.eps = eps
        return out

    @staticmethod
    def backward(ctx, grad_out):
        x, w, idx, m, out, denom = ctx.saved_tensors
        grad_out = grad_out.contiguous()
        n, k, cmid = w.shape
        grad_x = torch.zeros_like(x)
        grad_w = torch.empty_like(w)
        grad_m = torch.empty_like(m)
        if n:
            # Row dot products by bmm: (grad_out * out).sum(1) would allocate another (N, Cin*Cmid).
            grad_dot_out = torch.bmm(grad_out.unsqueeze(1), out.unsqueeze(2)).view(n)
            with torch_stream(x.device) as wd:
                neighbour_args = {"w": kernel_arg(w), "idx": kernel_arg(idx), "m": kernel_arg(m),
                                  "denom": kernel_arg(denom)}
                launch(typed_kernel(pointconv.aggregate_backward_x_kernel, x.dtype), dim=(n, x.shape[1]),
                       inputs={"grad_out": kernel_arg(grad_out), **neighbour_args},
                       outputs={"grad_x": kernel_arg(grad_x)}, device=wd)
                # CUDA: one lane per four j of a neighbour (they must fit a warp's aligned lanes).
                quads = cmid // 4
                lanes = quads if (wd.is_cuda and cmid % 4 == 0 and quads <= collectives.WARP_LANES
                                  and quads & (quads - 1) == 0) else 1
                launch(typed_kernel(pointconv.aggregate_backward_wm_kernel, x.dtype), dim=(n, k, lanes),
                       inputs={"grad_out": kernel_arg(grad_out), "grad_dot_out": kernel_arg(grad_dot_out),
                               "x": kernel_arg(x), **neighbour_args, "eps": ctx.eps, "lanes": lanes},
                       outputs={"grad_w": kernel_arg(grad_w), "grad_m": kernel_arg(grad_m)}, device=wd)
        return grad_x, grad_w, None, grad_m, None


def masked_pointconv_aggregate(x, w, idx, m, eps: float = 1e-6) -> torch.Tensor:
    """Masked, normalised PointConv neighbourhood sum (paper eq. 11), fused.

    ``out[n, c*Cmid + j] = sum_k m[n,k] x[idx[n,k], c] w[n,k,j] / max(sum_k m[n,k], eps)``

    Args:
        x: input features (P, Cin) of the source points.
        w: kernel-MLP weights (N, K, Cmid) for each query's neighbours.
        idx: (N, K) int64 indices into ``x``, -1 for padding (ignored).
        m: (N, K) masks, ``w_i . w_0`` (object conv) or ``1 - w_i . w_0`` (relational conv).
        eps: floor of the normaliser, so an all-zero mask row gives zeros.

    Returns:
        (N, Cin * Cmid), differentiable in x, w and m. Never materialises (N, K, Cin).
    """
    x = check_tensor("x", x, (None, None), dtypes=_FLOATS)
    w = check_tensor("w", w, (None, None, None), dtypes=(x.dtype,), device=x.device)
    n, k, cmid = w.shape
    idx = check_tensor("idx", idx, (n, k), dtypes=(torch.int64,), device=x.device)
    m = check_tensor("m", m, (n, k), dtypes=(x.dtype,), device=x.device)
    span = checked_range(idx)
    if span and (span[0] < -1 or span[1] >= len(x)):
        raise ValueError(f"idx: values must be -1 (padding) or lie in [0, {len(x)}) (rows of x), "
                         f"got {span[0]}..{span[1]}")
    if not (isinstance(eps, float) and eps > 0):
        raise ValueError(f"eps: expected a float > 0, got {eps!r}")
    return _MaskedAggregate.apply(x.contiguous(), w.contiguous(), idx.contiguous(), m.contiguous(), eps)


# -- rigid fitting ---------------------------------------------------------------------------
def _point_args(src, dst, weights, segment_ids) -> dict:
    """The rigid-fit kernels' point parameters."""
    return {"src": kernel_arg(src), "dst": kernel_arg(dst), "weights": kernel_arg(weights),
            "segment": kernel_arg(segment_ids)}


def _sum_args(wsum, src_sum, dst_sum) -> dict:
    """The rigid-fit kernels' per-segment weight and weighted point sums."""
    return {"wsum": kernel_arg(wsum), "src_sum": kernel_arg(src_sum, wp.vec3d),
            "dst_sum": kernel_arg(dst_sum, wp.vec3d)}


def _svd_args(svd_u, svd_s, svd_v, valid) -> dict:
    """The rigid solve's SVD factors and validity, which its adjoint reads."""
    return {"svd_u": kernel_arg(svd_u, wp.mat33d), "svd_s": kernel_arg(svd_s, wp.vec3d),
            "svd_v": kernel_arg(svd_v, wp.mat33d), "valid": kernel_arg(valid)}


class _FitRigid(torch.autograd.Function):
    @staticmethod
    def forward(ctx, src, dst, weights, segment_ids, num_segments):
        dev, dt = src.device, src.dtype
        f64 = dict(dtype=torch.float64, device=dev)
        wsum = torch.zeros(num_segments, **f64)
        src_sum = torch.zeros(num_segments, 3, **f64)
        dst_sum = torch.zeros(num_segments, 3, **f64)
        count = torch.zeros(num_segments, dtype=torch.int32, device=dev)
        cov = torch.zeros(num_segments, 3, 3, **f64)
        R = torch.empty(num_segments, 3, 3, dtype=dt, device=dev)
        t = torch.empty(num_segments, 3, dtype=dt, device=dev)
        svd_u, svd_v = torch.empty(num_segments, 3, 3, **f64), torch.empty(num_segments, 3, 3, **f64)
        svd_s = torch.empty(num_segments, 3, **f64)
        valid = torch.empty(num_segments, dtype=torch.int32, device=dev)
        point_args = _point_args(src, dst, weights, segment_ids)
        sums = _sum_args(wsum, src_sum, dst_sum)
        with torch_stream(dev) as wd:
            if len(src):
                threads = -(-len(src) // rigid.ROWS_PER_THREAD)
                launch(typed_kernel(rigid.rigid_moments_kernel, src.dtype), dim=threads, inputs=point_args,
                       outputs={**sums, "count": kernel_arg(count)}, device=wd)
                launch(typed_kernel(rigid.rigid_covariance_kernel, src.dtype), dim=threads,
                       inputs={**point_args, **sums}, outputs={"cov": kernel_arg(cov, wp.mat33d)}, device=wd)
            svd = _svd_args(svd_u, svd_s, svd_v, valid)
            launch(typed_kernel(rigid.rigid_solve_kernel, src.dtype), dim=num_segments,
                   inputs={"cov": kernel_arg(cov, wp.mat33d), **sums, "count": kernel_arg(count)},
                   outputs={"rot": kernel_arg(R), "trans": kernel_arg(t), **svd}, device=wd)
        ctx.save_for_backward(src, dst, weights, segment_ids, wsum, src_sum, dst_sum, svd_u, svd_s, svd_v, valid)
        return R, t

    @staticmethod
    def backward(ctx, grad_R, grad_t):
        src, dst, weights, segment_ids, wsum, src_sum, dst_sum, svd_u, svd_s, svd_v, valid = ctx.saved_tensors
        s = len(wsum)
        grad_R = torch.zeros(s, 3, 3, dtype=src.dtype, device=src.device) if grad_R is None else grad_R.contiguous()
        grad_t = torch.zeros(s, 3, dtype=src.dtype, device=src.device) if grad_t is None else grad_t.contiguous()
        f64 = dict(dtype=torch.float64, device=src.device)
        grad_cov, grad_cs, grad_cd = torch.empty(s, 3, 3, **f64), torch.empty(s, 3, **f64), torch.empty(s, 3, **f64)
        grad_src, grad_dst, grad_w = torch.empty_like(src), torch.empty_like(dst), torch.empty_like(weights)
        seg_grads = {"grad_cov": kernel_arg(grad_cov, wp.mat33d), "grad_cs": kernel_arg(grad_cs, wp.vec3d),
                     "grad_cd": kernel_arg(grad_cd, wp.vec3d)}
        sums = _sum_args(wsum, src_sum, dst_sum)
        with torch_stream(src.device) as wd:
            launch(typed_kernel(rigid.rigid_backward_segment_kernel, src.dtype), dim=s,
                   inputs={"grad_rot": kernel_arg(grad_R), "grad_trans": kernel_arg(grad_t), "wsum": sums["wsum"],
                           "src_sum": sums["src_sum"], **_svd_args(svd_u, svd_s, svd_v, valid)},
                   outputs=seg_grads, device=wd)
            if len(src):
                launch(typed_kernel(rigid.rigid_backward_point_kernel, src.dtype), dim=len(src),
                       inputs={**_point_args(src, dst, weights, segment_ids), **sums, **seg_grads},
                       outputs={"grad_src": kernel_arg(grad_src), "grad_dst": kernel_arg(grad_dst),
                                "grad_weights": kernel_arg(grad_w)}, device=wd)
        return grad_src, grad_dst, grad_w, None, None


def fit_rigid(src, dst, segment_ids, num_segments: int, weights=None):
    """Weighted rigid fit (Kabsch / Umeyama, no scale) for every segment in one launch.

    Args:
        src, dst: corresponding points (N, 3) [m]; the fit maps src onto dst.
        segment_ids: (N,) int64 in [0, num_segments), e.g. the object of each point.
        num_segments: S >= 1.
        weights: optional (N,) >= 0 (e.g. soft object membership); 1 by default.

    Returns:
        R: (S, 3, 3) rotations (det +1) and t: (S, 3) with dst ~ R src + t.
        Segments with < 3 points of positive weight or a degenerate (collinear)
        spread get R = I and t = centroid difference (t = 0 without weight).
        Differentiable in src, dst and weights (hand-written polar-factor gradient).
    """
    src = check_tensor("src", src, (None, 3), dtypes=_FLOATS)
    n = len(src)
    dst = check_tensor("dst", dst, (n, 3), dtypes=(src.dtype,), device=src.device)
    segment_ids = check_tensor("segment_ids", segment_ids, (n,), dtypes=(torch.int64,), device=src.device)
    num_segments = check_int("num_segments", num_segments)
    span = checked_range(segment_ids)
    if span and (span[0] < 0 or span[1] >= num_segments):
        raise ValueError(f"segment_ids: values must lie in [0, num_segments={num_segments})")
    if weights is None:
        weights = torch.ones(n, dtype=src.dtype, device=src.device)
    weights = check_tensor("weights", weights, (n,), dtypes=(src.dtype,), device=src.device)
    span = checked_range(weights)
    if span and span[0] < 0:
        raise ValueError("weights: must be >= 0")
    return _FitRigid.apply(src.contiguous(), dst.contiguous(), weights.contiguous(), segment_ids.contiguous(),
                           num_segments)
