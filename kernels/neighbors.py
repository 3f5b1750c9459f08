"""Neighbour search over a grouped ``wp.HashGrid``: exact k nearest and radius (epsilon-ball) lists.

Every point carries a group id (its scene in a packed batch); a query only
visits points of its own group, so the scenes of a batch never see each other.
A hash-grid query returns candidate points from the cells overlapping the
search sphere; the kernels keep only those within ``radius``.
"""

import warp as wp

__all__ = ["KNN_MAX_K", "cell_order_kernel", "knn_kernel", "radius_count_kernel", "radius_fill_kernel"]


@wp.kernel(enable_backward=False)
def cell_order_kernel(grid: wp.uint64, order: wp.array(dtype=wp.int64)):
    """order[t] = the index of the t-th point in the grid's cell order."""
    t = wp.tid()
    order[t] = wp.int64(wp.hash_grid_point_id(grid, t))


KNN_MAX_K = 32  # longest neighbour list a query keeps in its thread's local arrays
_knn_dists = wp.types.vector(length=KNN_MAX_K, dtype=wp.float32)
_knn_ids = wp.types.vector(length=KNN_MAX_K, dtype=wp.int32)


@wp.kernel(enable_backward=False)
def knn_kernel(
    grid: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    order: wp.array(dtype=wp.int64),
    queries: wp.array(dtype=wp.vec3),
    query_groups: wp.array(dtype=wp.int32),
    radius: float,
    num_stages: int,
    k: int,
    queries_are_points: int,
    out_idx: wp.array2d(dtype=wp.int64),
    out_d2: wp.array2d(dtype=float),
):
    """The k (<= KNN_MAX_K) nearest points within ``radius``, by (distance, index); -1 / inf padded.

    ``points`` lie in the grid's cell order and ``order`` maps them back to the caller's
    indices, so the candidates of neighbouring threads are neighbouring memory. When the
    queries are those points, thread t takes the t-th of them and fills row ``order[t]``.
    The sorted list lives in the thread's local arrays (interleaved across a warp, so its
    reads and writes coalesce) and reaches the output row once, at the end.

    The search grows through ``num_stages`` radii radius / 2^(num_stages-1), ..., radius and
    stops at the first that holds >= k points: those k are then the nearest within
    ``radius`` too (every point outside lies farther), so the result is exact while dense
    regions scan only a small ball. A stage is skipped when the count found so far could
    not reach k even growing with the volume (x8 per doubling).
    """
    t = wp.tid()
    row = t
    if queries_are_points != 0:
        row = int(order[t])
    p = queries[t]
    group = query_groups[t]
    dist = _knn_dists()
    ids = _knn_ids()
    rho = radius
    for s in range(num_stages - 1):
        rho *= 0.5
    count = int(0)
    stage = int(0)
    while stage < num_stages:
        last = stage == num_stages - 1
        if last:
            rho = radius
        r2 = rho * rho
        count = int(0)
        inside = int(0)
        worst = float(wp.inf)  # the k-th entry once the list is full
        worst_id = int(0)
        query = wp.hash_grid_query(grid, p, rho, group)
        index = int(0)
        while wp.hash_grid_query_next(query, index):
            d2 = wp.length_sq(points[index] - p)
            if d2 <= r2:
                inside += 1
                if count == k and d2 > worst:
                    continue
                cand = int(order[index])
                if count == k and d2 == worst and cand > worst_id:
                    continue
                # Insertion into the sorted list: shift larger entries one place right.
                j = wp.min(count, k - 1)
                while j > 0:
                    pd = dist[j - 1]
                    pi = ids[j - 1]
                    if pd > d2 or (pd == d2 and pi > cand):
                        dist[j] = pd
                        ids[j] = pi
                        j -= 1
                    else:
                        break
                dist[j] = d2
                ids[j] = cand
                count = wp.min(count + 1, k)
                if count == k:
                    worst = dist[k - 1]
                    worst_id = ids[k - 1]
        if inside >= k or last:
            break
        stage += 1
        rho *= 2.0
        while stage < num_stages - 1 and inside * 8 < k:
            stage += 1
            rho *= 2.0
            inside *= 8
    for j in range(k):
        if j < count:
            out_idx[row, j] = wp.int64(ids[j])
            out_d2[row, j] = dist[j]
        else:
            out_idx[row, j] = wp.int64(-1)
            out_d2[row, j] = wp.inf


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
