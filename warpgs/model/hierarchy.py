"""The point hierarchy the U-Net runs on: dense Gaussians, 2 cm and 5 cm voxel levels, and neighbour lists.

Built once per step and shared by every block: each coarse level averages the
points of one (scene, object, cell), or keeps one point of each (scene, cell)
(``ModelConfig.pooling``); neighbour lists are object-agnostic kNN (paper Sec.
3.4) from the query level to the source level, and the object masks
m = s(w_i, w_0) (Object conv) and 1 - s(w_i, w_0) (Relational conv) come from the
ID vectors, s their dot product or cosine similarity (``ModelConfig.id_similarity``).

The released code searches the object conv's neighbours once, from the last input
frame, and the relational conv's anew from the current positions; within one step
both are the positions at t, so one search per level pair serves both convs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..core import ops
from ..core.gaussians import scene_index
from .config import ModelConfig

__all__ = ["Level", "Neighbours", "Hierarchy", "PAIRS", "build_hierarchy"]

COSINE_EPS = 1e-8  # floor of |w_i| |w_0| in the cosine similarity: zero ID vectors (padding rows) give 0

# (query level, source level) pairs the U-Net convolves over.
PAIRS = ((0, 0), (1, 0), (1, 1), (2, 1), (2, 2), (1, 2), (0, 1))


@dataclass
class Level:
    positions: torch.Tensor  # (P, 3) [m]
    ids: torch.Tensor  # (P, M) object membership vectors (one-hot for hard IDs)
    offsets: torch.Tensor  # (B+1,) int64 scene boundaries
    cluster: torch.Tensor | None  # (P_finer,) int64: the point of this level each finer point pools into


@dataclass
class Neighbours:
    idx: torch.Tensor  # (Q, K) int64 into the source level, -1 padded
    rel: torch.Tensor  # (Q * K, 3) (p_i - p_0) / radius, rows of query q at q*K .. q*K+K-1 (padded: 0)
    same_object: torch.Tensor  # (Q, K) s(w_i, w_0): dot product or cosine similarity of the ID vectors
    valid: torch.Tensor  # (Q, K) 1 for a neighbour, 0 for padding, of the positions' dtype


@dataclass
class Hierarchy:
    levels: list[Level]
    neighbours: dict[tuple[int, int], Neighbours]
    counts: list  # clusters of each coarse level (see build_hierarchy)


def _chosen_points(fine: Level, cluster: torch.Tensor, rows: int, random: bool) -> torch.Tensor:
    """(rows,) int64: the row of ``fine`` that stands for each cluster, ``len(fine.positions)`` where
    no point is in it. Random in training (every point of a cluster equally likely), else the
    point nearest the cluster's mean (ties: the lowest row), so that eval steps repeat."""
    n = len(fine.positions)
    points = fine.positions.detach()
    if random:
        score = torch.rand(n, dtype=points.dtype, device=points.device)
    else:
        score = (points - ops.voxel_pool(points, cluster, rows).index_select(0, cluster)).square().sum(1)
    # Fixed-size scatters (no host reads): the lowest score of each cluster, then its lowest row.
    best = torch.full((rows,), math.inf, dtype=score.dtype, device=score.device).scatter_reduce(
        0, cluster, score, "amin")
    row = torch.arange(n, device=score.device)
    candidates = torch.where(score == best.index_select(0, cluster), row, n)
    return torch.full((rows,), n, dtype=torch.int64, device=score.device).scatter_reduce(0, cluster, candidates, "amin")


def _pool_level(fine: Level, cell: float, capacity: int | None, pooling: str,
                training: bool) -> tuple[Level, torch.Tensor | int]:
    """The coarse level of ``fine`` and its number of clusters (a device scalar with ``capacity``).

    ``pooling`` "object_mean": one point per (scene, object, cell), the mean of its points and
    of their ids; "random_point": one point per (scene, cell), one of its points with that
    point's ids (see ``_chosen_points``; ``training`` picks at random).

    With a capacity the level has exactly that many rows: its real points come first (rows
    below ``offsets[-1]``), the rest are padding at the origin with zero ids, in scene B past
    the last offset, where every search keeps them apart from the real points.
    """
    num_scenes = len(fine.offsets) - 1
    m = fine.ids.shape[1]
    scene = scene_index(fine.offsets, len(fine.positions))
    groups = scene * m + fine.ids.argmax(1) if pooling == "object_mean" else scene
    if capacity is not None:
        groups = torch.where(scene < num_scenes, groups, -1)  # the finer level's padding pools nowhere
    cluster, count = ops.voxel_clusters(fine.positions, cell, groups, capacity=capacity)
    kept = count if capacity is None else capacity
    rows = count if capacity is None else capacity + 1  # row `capacity`: overflow and padding, dropped
    if pooling == "object_mean":
        positions = ops.voxel_pool(fine.positions, cluster, rows)[:kept]
        ids = ops.voxel_pool(fine.ids, cluster, rows)[:kept]
    else:
        chosen = _chosen_points(fine, cluster, rows, training)[:kept]
        # Row n of the padded copies: the origin and zero ids, for clusters no point is in.
        positions = torch.cat([fine.positions, fine.positions.new_zeros(1, 3)]).index_select(0, chosen)
        ids = torch.cat([fine.ids, fine.ids.new_zeros(1, m)]).index_select(0, chosen)
    # Clusters are ordered by group (scene first), so each scene's clusters are contiguous;
    # rows no point pools into stay in scene B, after the last offset.
    cluster_scene = torch.full((rows,), num_scenes, dtype=torch.int64, device=scene.device).scatter_(
        0, cluster, scene)[:kept]
    # A fixed-size scatter, not bincount (which reads the largest value on the host).
    per_scene = torch.zeros(num_scenes + 1, dtype=torch.int64, device=scene.device).scatter_add_(
        0, cluster_scene, torch.ones_like(cluster_scene))
    offsets = torch.cat([per_scene.new_zeros(1), per_scene[:num_scenes].cumsum(0)])
    return Level(positions, ids, offsets, cluster), count


def build_hierarchy(positions: torch.Tensor, ids: torch.Tensor, offsets: torch.Tensor, config: ModelConfig,
                    knn_stages: dict | None = None, capacities: tuple[int, ...] | None = None,
                    training: bool = False) -> Hierarchy:
    """Levels and neighbour lists for dense ``positions`` (N, 3) with membership ``ids`` (N, M).

    ``training``: the random choice of ``pooling="random_point"`` (else its deterministic one).

    ``knn_stages`` maps a (query, source) level pair to the knn search stages to use; pairs
    missing from it are planned (one host read each, see ``ops.knn_stages``) and added, so a
    caller that keeps the dict across steps skips those reads.

    ``capacities`` (one per voxel level) pads the coarse levels to fixed sizes (see
    ``_pool_level``), so that, with every pair's stages in ``knn_stages``, nothing is read
    back to the host and every shape is fixed: the build can be captured in a CUDA graph.
    ``Hierarchy.counts`` then holds each coarse level's cluster count as a device scalar
    (above the capacity where clusters were dropped); without capacities, ints.
    """
    if capacities is not None and len(capacities) != len(config.voxel_sizes):
        raise ValueError(f"capacities: expected {len(config.voxel_sizes)} (one per voxel level), got {capacities!r}")
    levels = [Level(positions, ids, offsets, None)]
    counts = []
    for i, cell in enumerate(config.voxel_sizes):
        level, count = _pool_level(levels[-1], cell, None if capacities is None else capacities[i], config.pooling,
                                   training)
        levels.append(level)
        counts.append(count)
    neighbours = {}
    grids = {}  # (source level, radius, stages): one sort of a level for every search that reads it alike
    for q, s in PAIRS:
        radius = max(config.radii[q], config.radii[s])
        k = config.k[q]  # the released code's k follows the query level, across levels too
        src, qry = levels[s], levels[q]
        search = dict(offsets=src.offsets, queries=qry.positions, query_offsets=qry.offsets)  # knn detaches
        stages = None if knn_stages is None else knn_stages.get((q, s))
        if stages is None and knn_stages is not None:
            stages = knn_stages[(q, s)] = ops.knn_stages(src.positions, k, radius, **search)
        grid = None
        if stages is not None:
            key = (s, radius, stages)
            if key not in grids:
                grids[key] = ops.knn_grid(src.positions, radius, stages, offsets=src.offsets)
            grid = grids[key]
        idx, _ = ops.knn(src.positions, k, radius, stages=stages, grid=grid, **search)
        valid = (idx >= 0).to(positions.dtype)
        # Padded slots (idx -1) read point 0: the aggregate ignores their masks (see pointconv), and
        # their rel is zeroed, so that no layer (the bottleneck's BatchNorm statistics) sees point 0.
        # index_select, not src[safe]: its backward adds with atomics (index_add_) where advanced
        # indexing's sorts the indices (4% of a training iteration on the H100).
        safe = idx.clamp_min(0).flatten()
        rel = (src.positions.index_select(0, safe).view(*idx.shape, 3) - qry.positions[:, None, :]) / radius
        rel = (rel * valid[..., None]).flatten(0, 1)
        neighbour_ids = src.ids.index_select(0, safe).view(*idx.shape, -1)
        same = (neighbour_ids * qry.ids[:, None, :]).sum(-1)
        if config.id_similarity == "cosine":
            same = same / (neighbour_ids.norm(dim=-1) * qry.ids.norm(dim=-1)[:, None]).clamp_min(COSINE_EPS)
        neighbours[(q, s)] = Neighbours(idx, rel, same, valid)
    return Hierarchy(levels, neighbours, counts)
