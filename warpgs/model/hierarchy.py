"""The point hierarchy the U-Net runs on: dense Gaussians, 2 cm and 5 cm voxel levels, and neighbour lists.

Built once per step and shared by every block: each coarse level averages the
points of one (scene, object, cell); neighbour lists are object-agnostic kNN
(paper Sec. 3.4) from the query level to the source level, and the object masks
m = w_i . w_0 (Object conv) and 1 - w_i . w_0 (Relational conv) come from the
ID vectors.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .. import ops
from ..gaussians import scene_index
from .config import ModelConfig

__all__ = ["Level", "Neighbours", "Hierarchy", "PAIRS", "build_hierarchy"]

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
    rel: torch.Tensor  # (Q * K, 3) (p_i - p_0) / radius, rows of query q at q*K .. q*K+K-1 (padded: any)
    same_object: torch.Tensor  # (Q, K) w_i . w_0


@dataclass
class Hierarchy:
    levels: list[Level]
    neighbours: dict[tuple[int, int], Neighbours]
    counts: list  # clusters of each coarse level (see build_hierarchy)


def _pool_level(fine: Level, cell: float, capacity: int | None) -> tuple[Level, torch.Tensor | int]:
    """The coarse level of ``fine`` and its number of clusters (a device scalar with ``capacity``).

    With a capacity the level has exactly that many rows: its real points come first (rows
    below ``offsets[-1]``), the rest are padding at the origin with zero ids, in scene B past
    the last offset, where every search keeps them apart from the real points.
    """
    num_scenes = len(fine.offsets) - 1
    m = fine.ids.shape[1]
    scene = scene_index(fine.offsets, len(fine.positions))
    groups = scene * m + fine.ids.argmax(1)
    if capacity is not None:
        groups = torch.where(scene < num_scenes, groups, -1)  # the finer level's padding pools nowhere
    cluster, count = ops.voxel_clusters(fine.positions, cell, groups, capacity=capacity)
    kept = count if capacity is None else capacity
    rows = count if capacity is None else capacity + 1  # row `capacity`: overflow and padding, dropped
    positions = ops.voxel_pool(fine.positions, cluster, rows)[:kept]
    ids = ops.voxel_pool(fine.ids, cluster, rows)[:kept]
    # Clusters are ordered by group = scene * M + object, so each scene's clusters are contiguous;
    # rows no point pools into stay in scene B, after the last offset.
    cluster_scene = torch.full((rows,), num_scenes, dtype=torch.int64, device=scene.device).scatter_(
        0, cluster, scene)[:kept]
    # A fixed-size scatter, not bincount (which reads the largest value on the host).
    per_scene = torch.zeros(num_scenes + 1, dtype=torch.int64, device=scene.device).scatter_add_(
        0, cluster_scene, torch.ones_like(cluster_scene))
    offsets = torch.cat([per_scene.new_zeros(1), per_scene[:num_scenes].cumsum(0)])
    return Level(positions, ids, offsets, cluster), count


def build_hierarchy(positions: torch.Tensor, ids: torch.Tensor, offsets: torch.Tensor, config: ModelConfig,
                    knn_stages: dict | None = None, capacities: tuple[int, ...] | None = None) -> Hierarchy:
    """Levels and neighbour lists for dense ``positions`` (N, 3) with membership ``ids`` (N, M).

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
        level, count = _pool_level(levels[-1], cell, None if capacities is None else capacities[i])
        levels.append(level)
        counts.append(count)
    neighbours = {}
    for q, s in PAIRS:
        radius = max(config.radii[q], config.radii[s])
        src, qry = levels[s], levels[q]
        search = dict(offsets=src.offsets, queries=qry.positions, query_offsets=qry.offsets)  # knn detaches
        stages = None if knn_stages is None else knn_stages.get((q, s))
        if stages is None and knn_stages is not None:
            stages = knn_stages[(q, s)] = ops.knn_stages(src.positions, config.k, radius, **search)
        idx, _ = ops.knn(src.positions, config.k, radius, stages=stages, **search)
        # Padded slots (idx -1) read point 0: the aggregate ignores their rel and masks (see pointconv).
        # index_select, not src[safe]: its backward adds with atomics (index_add_) where advanced
        # indexing's sorts the indices (4% of a training iteration on the H100).
        safe = idx.clamp_min(0).flatten()
        rel = (src.positions.index_select(0, safe).view(*idx.shape, 3) - qry.positions[:, None, :]) / radius
        rel = rel.flatten(0, 1)
        same = (src.ids.index_select(0, safe).view(*idx.shape, -1) * qry.ids[:, None, :]).sum(-1)
        neighbours[(q, s)] = Neighbours(idx, rel, same)
    return Hierarchy(levels, neighbours, counts)
