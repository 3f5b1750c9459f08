"""Neighbour search over a grouped ``wp.HashGrid``: exact k nearest and radius (epsilon-ball) lists.

Every point carries a group id (its scene in a packed batch); a query only
visits points of its own group, so the scenes of a batch never see each other.
A hash-grid query returns candidate points from the cells overlapping the
search sphere; the kernels keep only those within ``radius``.
"""

import warp as wp

__all__ = ["knn_kernel", "radius_count_kernel", "radius_fill_kernel"]


@wp.kernel(enable_backward=False)
def knn_kernel(
    grid: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    queries: wp.array(dtype=wp.vec3),
    query_groups: wp.array(dtype=wp.int32),
    radius: float,
    k: int,
    queries_are_points: int,
    out_idx: wp.array2d(dtype=wp.int64),
    out_d2: wp.array2d(dtype=float),
):
    """Row q of ``out_idx``/``out_d2``: the k nearest points within ``radius``, by (distance, index); -1 / inf padded.

    When the queries are the grid's own points, thread t takes the t-th point in
    cell order, so neighbouring threads read neighbouring cells (memory coherence).
    """
    q = wp.tid()
    if queries_are_points != 0:
        q = wp.hash_grid_point_id(grid, q)
    p = queries[q]
    r2 = radius * radius
    for j in range(k):
        out_idx[q, j] = wp.int64(-1)
        out_d2[q, j] = wp.inf
    count = int(0)
    query = wp.hash_grid_query(grid, p, radius, query_groups[q])
    index = int(0)
    while wp.hash_grid_query_next(query, index):
        d2 = wp.length_sq(points[index] - p)
        if d2 <= r2:
            cand = wp.int64(index)
            last_d = out_d2[q, k - 1]
            last_i = out_idx[q, k - 1]
            # The list is full and this candidate is not closer than its last entry.
            if count == k and (d2 > last_d or (d2 == last_d and cand > last_i)):
                continue
            # Insertion into the sorted row: shift larger entries one place right.
            j = wp.min(count, k - 1)
            while j > 0:
                pd = out_d2[q, j - 1]
                pi = out_idx[q, j - 1]
                if pd > d2 or (pd == d2 and pi > cand):
                    out_d2[q, j] = pd
                    out_idx[q, j] = pi
                    j -= 1
                else:
                    break
            out_d2[q, j] = d2
            out_idx[q, j] = cand
            count = wp.min(count + 1, k)


@wp.kernel(enable_backward=False)
def radius_count_kernel(
    grid: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    queries: wp.array(dtype=wp.vec3),
    query_groups: wp.array(dtype=wp.int32),
    radius: float,
    counts: wp.array(dtype=wp.int64),
):
    """Number of points within ``radius`` of each query (first pass of the CSR radius search)."""
    q = wp.tid()
    p = queries[q]
    r2 = radius * radius
    n = wp.int64(0)
    query = wp.hash_grid_query(grid, p, radius, query_groups[q])
    index = int(0)
    while wp.hash_grid_query_next(query, index):
        if wp.length_sq(points[index] - p) <= r2:
            n += wp.int64(1)
    counts[q] = n


@wp.kernel(enable_backward=False)
def radius_fill_kernel(
    grid: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    queries: wp.array(dtype=wp.vec3),
    query_groups: wp.array(dtype=wp.int32),
    radius: float,
    row_splits: wp.array(dtype=wp.int64),
    out_idx: wp.array(dtype=wp.int64),
):
    """Second pass: write each query's neighbours into its CSR row ``row_splits[q]:row_splits[q+1]``."""
    q = wp.tid()
    p = queries[q]
    r2 = radius * radius
    slot = row_splits[q]
    query = wp.hash_grid_query(grid, p, radius, query_groups[q])
    index = int(0)
    while wp.hash_grid_query_next(query, index):
        if wp.length_sq(points[index] - p) <= r2:
            out_idx[slot] = wp.int64(index)
            slot += wp.int64(1)
