"""Neighbour search over the Warp kernels in ``warpgs.kernels.neighbors``: :func:`knn`,
:func:`knn_stages` and :func:`radius_neighbors`, grouped cell-grid searches (one sort per grid build)
that keep the scenes of a packed batch apart. Their torch twins: ``warpgs.kernels.reference.knn``,
``radius_neighbors``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import warp as wp

from ...kernels import collectives, neighbors
from ...kernels.launch import launch
from ...utils.bridge import kernel_arg, torch_stream
from ...utils.checks import check_int, check_offsets, check_tensor, values_trusted
from ..gaussians import scene_index
from ._common import FLOATS

__all__ = ["KnnGrid", "knn", "knn_grid", "knn_stages", "radius_neighbors"]

# Grid buckets per axis (cells hash into them, so any extent works): at most 128 on CUDA, 64
# on CPU, where (one thread) 128^3 buckets cost 2.2 ms a build (vs 0.24 ms for 64^3) and their
# 16 MB of bounds miss the cache in every query (a 5k-Gaussian step took 506 ms there, 250 ms
# with 64^3). Small clouds (the U-Net's coarse levels) take fewer: the bounds are zeroed on
# every build, and about 8 buckets per point keep collisions (extra candidates) rare. A search
# box must not wrap onto itself (see ``neighbors.box_size``): a grid has at least as many
# buckets per axis as its widest search box has cells, whatever the point count.
_GRID_DIM_CPU = 64
_GRID_DIM_CUDA = 128
_GRID_DIM_MIN = 16


def _grid_dim(n: int, wd, box_cells: int) -> int:
    """Buckets per axis for ``n`` points whose widest search box spans ``box_cells`` cells."""
    dim = _GRID_DIM_MIN
    while dim ** 3 < 8 * n and dim < (_GRID_DIM_CPU if wd.is_cpu else _GRID_DIM_CUDA):
        dim *= 2
    while dim < box_cells:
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


def _cell_grid(points: torch.Tensor, cell_size: float, radius: float, wd) -> _CellGrid:
    """Sort ``points`` (N, 4) (x, y, z, group) into a grid of ``cell_size`` cells, searched
    within at most ``radius``."""
    # 2 radius / cell + 2 cells per axis, the rounding slack on both sides, one more for inv_cell's rounding.
    dim = _grid_dim(len(points), wd, math.ceil(2 * radius / cell_size) + 3 + 2 * neighbors.BOX_SLACK_CELLS)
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


def _check_radius(radius) -> float:
    if not (isinstance(radius, (int, float)) and math.isfinite(radius) and radius > 0):
        raise ValueError(f"radius: expected a finite number > 0, got {radius!r}")
    return float(radius)


def _prepare_search(points, radius, offsets, queries, query_offsets, grid=None):
    """(points, queries, scene origins): points and queries as the kernels take them (see
    ``_with_groups``), the same tensor for a self-search. With ``grid`` (a :class:`KnnGrid` of
    these points), its sorted points and origins."""
    points = check_tensor("points", points, (None, 3), dtypes=FLOATS)
    if points.shape[0] == 0:
        raise ValueError("points: the point set is empty")
    _check_radius(radius)
    offsets = _check_offsets("offsets", offsets, len(points), points.device)
    if offsets is not None and len(offsets) - 1 > neighbors.MAX_GROUPS:
        raise ValueError(f"offsets: at most {neighbors.MAX_GROUPS} scenes, got {len(offsets) - 1}")
    if queries is None:
        if query_offsets is not None:
            raise ValueError("query_offsets: given without queries")
        queries, query_offsets = points, offsets
    else:
        queries = check_tensor("queries", queries, (None, 3), dtypes=FLOATS, device=points.device)
        query_offsets = _check_offsets("query_offsets", query_offsets, len(queries), points.device)
        if (offsets is None) != (query_offsets is None) or (
                offsets is not None and len(offsets) != len(query_offsets)):
            raise ValueError("query_offsets: must give as many scenes as offsets (both or neither)")
    # Both searched relative to the points' scene origins: the kernels' float32 resolves the
    # radius at any distance from the origin (see _with_groups).
    if grid is None:
        origins = _scene_origins(points, offsets)
        pts = _with_groups("points", points, offsets, origins, radius)
    else:
        origins, pts = grid.origins, grid.cells.points
    qs = pts if queries is points and query_offsets is offsets else \
        _with_groups("queries", queries, query_offsets, origins, radius)
    return pts, qs, origins


KNN_MAX_STAGES = 7  # knn's search radii: radius / 2^(stages-1), ..., radius (see neighbors.knn_kernel)
KNN_DENSITY_SAMPLE = 1024  # queries whose neighbour counts pick the stages
KNN_WARP_QUERIES = 65536  # below this many queries a CUDA search gives each query a warp
KNN_CELL_COST = 1.0  # a visited grid cell's cost in the stage plan, in candidate points


def _radius_search(grid: _CellGrid, qs, radius: float, wd, row_splits=None, counts=None, out_idx=None):
    """One pass of ``neighbors.radius_search_kernel``: ``counts`` (Q, J) int32, zeroed (no
    ``out_idx``), or the CSR fill."""
    empty = torch.empty(0, dtype=torch.int64, device=qs.device)
    no_counts = torch.empty(0, 1, dtype=torch.int32, device=qs.device)
    launch(neighbors.radius_search_kernel, dim=len(qs),
           inputs={**grid.args(), "queries": kernel_arg(qs, wp.vec4), "radius": float(radius),
                   "row_splits": kernel_arg(empty if row_splits is None else row_splits)},
           outputs={"counts": kernel_arg(no_counts if counts is None else counts, wp.int32),
                    "out_idx": kernel_arg(empty if out_idx is None else out_idx)}, device=wd)


def _stage_cell(radius: float, stages: int) -> float:
    """The grid cell of a search in ``stages`` stages: twice the first stage's radius (that
    stage's box spans 2 cells per axis, 3 where it straddles a cell boundary), the radius itself
    for one stage."""
    return radius / 2 ** max(stages - 2, 0)


def _stage_costs(counts: torch.Tensor, k: int) -> torch.Tensor:
    """(KNN_MAX_STAGES,) the modelled work of a search in 1 .. KNN_MAX_STAGES stages, summed over
    queries whose counts (Q, KNN_MAX_STAGES) within radius / 2^j are given.

    A query runs stages from radius / 2^(stages-1) outwards and stops at the first ball holding
    >= k points. A stage of radius r over cells of size c costs the points of its box (on a
    surface, the ball's count times the area of a box of half-width r + c/2 over the disc's) plus
    ``KNN_CELL_COST`` for each cell of the box inside the sphere's reach (~pi/6 of the
    (2 r / c + 2)^3 cells the box spans at most; with the mean, (2 r / c + 1)^3, the plans of
    docs/benchmarks.md's CPU sweep came out one stage too many). Left out: a later stage skips the cells
    wholly inside the last ball and, where its count is far below k, whole stages; the lists'
    insertions (they bind k = 32 searches of sparse points); the grid's build.
    """
    n = counts.double()
    costs = []
    for stages in range(1, KNN_MAX_STAGES + 1):
        cell = _stage_cell(1.0, stages)
        cost = torch.zeros(len(n), dtype=torch.float64, device=n.device)
        running = torch.ones(len(n), dtype=torch.bool, device=n.device)
        for j in range(stages - 1, -1, -1):
            r = 0.5 ** j
            points = n[:, j] * (1 + cell / (2 * r)) ** 2 * (4 / math.pi)
            cells = (2 * r / cell + 2) ** 3 * (math.pi / 6)
            cost += torch.where(running, points + KNN_CELL_COST * cells, 0.0)
            running &= n[:, j] < k
        costs.append(cost.sum())
    return torch.stack(costs)


def _knn_stages(grid: _CellGrid, qs, radius: float, k: int, wd) -> int:
    """The stage count of least modelled work (``_stage_costs``) for a sample of the queries,
    from their counts within radius / 2^j (one counting pass of ``neighbors.radius_search_kernel``).

    Where the radius holds far more than k points (dense surfaces, coarse queries into dense
    levels) a search that starts from a small ball scans far fewer points; where it holds about
    k, one stage is cheapest (a staged search would visit more, smaller cells).
    """
    return 1 + int(_knn_stage_costs(grid, qs, radius, k, wd).argmin())


def _knn_stage_costs(grid: _CellGrid, qs, radius: float, k: int, wd) -> torch.Tensor:
    """(KNN_MAX_STAGES,) ``_stage_costs`` of the plan's sample of the queries (every
    ``len(qs) // KNN_DENSITY_SAMPLE``-th)."""
    stride = max(1, len(qs) // KNN_DENSITY_SAMPLE)
    return _stage_costs(_shell_counts(grid, qs[::stride].contiguous(), radius, wd), k)


def _shell_counts(grid: _CellGrid, qs, radius: float, wd) -> torch.Tensor:
    """(Q, KNN_MAX_STAGES) int32: the points of ``grid`` within radius / 2^j of each query (x, y, z, group)."""
    counts = torch.zeros(len(qs), KNN_MAX_STAGES, dtype=torch.int32, device=qs.device)
    _radius_search(grid, qs, radius, wd, counts=counts)
    return counts


def _check_k(k) -> int:
    return check_int("k", k, 1, neighbors.KNN_MAX_K, why="lists live in the thread's local arrays")


@dataclass(eq=False)
class KnnGrid:
    """The points of knn searches within ``radius`` in ``stages`` stages, sorted once into their
    cell grid (:func:`knn_grid`), for every :func:`knn` call over them (``grid=``): any queries
    and k, no sort. Changing the points in place afterwards makes :func:`knn` refuse it."""

    points: torch.Tensor  # the (N, 3) tensor it was built from
    version: int  # that tensor's version counter then
    offsets: torch.Tensor | None  # its scene boundaries, as given
    radius: float
    stages: int
    origins: torch.Tensor  # (B, 3) the scene origins the search coordinates are relative to
    cells: _CellGrid


def knn_grid(points, radius: float, stages: int, offsets=None) -> KnnGrid:
    """Sort ``points`` (N, 3) once for several :func:`knn` calls with this ``radius``, ``stages``
    and ``offsets`` (arguments as in :func:`knn`). ``stages`` must be given, so that inside
    ``trusted_values()`` nothing is read back to the host (capturable, as :func:`knn`)."""
    stages = check_int("stages", stages, 1, KNN_MAX_STAGES)
    pts, _, origins = _prepare_search(points, radius, offsets, None, None)
    with torch_stream(pts.device) as wd:
        cells = _cell_grid(pts, _stage_cell(radius, stages), radius, wd)
    return KnnGrid(points, points._version, offsets, float(radius), stages, origins, cells)


def _check_grid(grid, points, offsets, radius, stages) -> int:
    """``grid``'s stages, where it was built for these points (unchanged since), offsets, radius
    (and stages)."""
    if not isinstance(grid, KnnGrid):
        raise TypeError(f"grid: expected a KnnGrid (ops.knn_grid), got {type(grid).__name__}")
    if grid.points is not points or grid.offsets is not offsets:
        raise ValueError("grid: built from other points or offsets (pass the same tensors)")
    if points._version != grid.version:
        raise ValueError("grid: its points were changed in place since it was built (build it again)")
    radius = _check_radius(radius)
    if radius != grid.radius or (stages is not None and stages != grid.stages):
        asked = f"radius {radius}" + ("" if stages is None else f" in {stages} stages")
        raise ValueError(f"grid: built for radius {grid.radius} in {grid.stages} stages, searched with {asked}")
    return grid.stages


def knn(points, k: int, radius: float, offsets=None, queries=None, query_offsets=None, stages: int | None = None,
        grid: KnnGrid | None = None):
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
        grid: the points already sorted (:func:`knn_grid` of the same ``points``, ``offsets``,
            ``radius`` and stages), so that several searches of one point set sort it once.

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
    if grid is not None:
        stages = _check_grid(grid, points, offsets, radius, stages)
    pts, qs, _ = _prepare_search(points, radius, offsets, queries, query_offsets, grid)
    idx = torch.empty(len(qs), k, dtype=torch.int64, device=pts.device)
    d2 = torch.empty(len(qs), k, dtype=torch.float32, device=pts.device)
    with torch_stream(pts.device) as wd:
        if grid is not None:
            cells = grid.cells
        else:
            planning_cells = None
            if stages is None:
                planning_cells = _cell_grid(pts, radius, radius, wd)
                stages = _knn_stages(planning_cells, qs, radius, k, wd)
            cell = _stage_cell(radius, stages)
            cells = planning_cells if planning_cells is not None and cell == radius else \
                _cell_grid(pts, cell, radius, wd)
        # Queries in cell order, so neighbouring threads search neighbouring cells.
        if qs is pts:
            rows, sorted_queries = cells.order, cells.points
        else:
            _, rows = _cell_order(qs, cells.inv_cell, cells.dim, wd)
            sorted_queries = qs[rows]
        # A warp per query where a thread per query would leave most of the GPU idle.
        lanes = collectives.WARP_LANES if wd.is_cuda and len(qs) < KNN_WARP_QUERIES else 1
        launch(neighbors.knn_kernel, dim=(len(qs), lanes),
               inputs={**cells.args(), "queries": kernel_arg(sorted_queries, wp.vec4), "query_rows": kernel_arg(rows),
                       "radius": float(radius), "num_stages": stages, "k": k, "lanes": lanes},
               outputs={"out_idx": kernel_arg(idx), "out_d2": kernel_arg(d2)}, device=wd)
    return idx, d2


def knn_stages(points, k: int, radius: float, offsets=None, queries=None, query_offsets=None) -> int:
    """The search stages :func:`knn` would pick for these arguments (one host read)."""
    k = _check_k(k)
    pts, qs, _ = _prepare_search(points, radius, offsets, queries, query_offsets)
    with torch_stream(pts.device) as wd:
        return _knn_stages(_cell_grid(pts, radius, radius, wd), qs, radius, k, wd)


def radius_neighbors(points, radius: float, offsets=None, queries=None, query_offsets=None):
    """All neighbours within ``radius`` (the epsilon-ball graph), as CSR.

    Returns ``idx`` (E,) int64 indices into ``points`` and ``row_splits`` (Q+1,)
    int64: the neighbours of query q are ``idx[row_splits[q]:row_splits[q+1]]``
    (in no particular order). Arguments as in :func:`knn`.
    """
    pts, qs, _ = _prepare_search(points, radius, offsets, queries, query_offsets)
    counts = torch.zeros(len(qs), 1, dtype=torch.int32, device=pts.device)
    with torch_stream(pts.device) as wd:
        grid = _cell_grid(pts, radius, radius, wd)
        _radius_search(grid, qs, radius, wd, counts=counts)
        row_splits = torch.zeros(len(qs) + 1, dtype=torch.int64, device=pts.device)
        torch.cumsum(counts[:, 0], 0, out=row_splits[1:])
        idx = torch.empty(int(row_splits[-1]), dtype=torch.int64, device=pts.device)
        if len(idx):
            _radius_search(grid, qs, radius, wd, row_splits=row_splits, out_idx=idx)
    return idx, row_splits
