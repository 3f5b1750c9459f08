"""Neighbour search over a cell-sorted grid: exact k nearest and radius (epsilon-ball) lists.

The grid is built with one sort: every point gets the bucket of its (cell, group)
(cells hash into ``dim``^3 buckets by wrapping, so any extent works), the points
are sorted by bucket, and ``cell_starts`` / ``cell_ends`` hold each bucket's range
of the sorted points. Points and queries travel as (x, y, z, group) vec4s, so one
load gives both. A query visits the buckets of the cells its search sphere overlaps
and keeps the points of its own group (its scene in a packed batch) within the
radius; buckets that two cells or groups share only add candidates.

Unlike ``wp.HashGrid`` the grid is plain arrays the caller owns (torch tensors),
so several grids can live at once and building one launches no host copies,
which keeps the search capturable in a CUDA graph.
"""

import warp as wp

from .collectives import group_min, group_sum, key_distance, key_index, order_key

__all__ = ["KNN_MAX_K", "MAX_GROUPS", "grid_keys_kernel", "grid_ranges_kernel", "knn_kernel", "radius_search_kernel"]

# Odd multiples of a group id added to its cell coordinates, so the scenes of a packed batch,
# which overlap in space, land in different buckets.
_GROUP_SHIFT_X = 37
_GROUP_SHIFT_Y = 17
_GROUP_SHIFT_Z = 53
MAX_GROUPS = 1 << 24  # group ids travel as float32, exact below 2^24
_CELL_LIMIT = 1.0e9  # |cell coordinate| bound, so far-away points cannot overflow an int


# Rounding slack of cell-unit coordinates: a float32 product and its floor are each off by up to
# ~eps |u| cells, so the box bounds and cell skips widen by 4 eps |u| (plus 1e-3 cells). At the
# float32 resolution knn accepts (ops' KNN_RADIUS_RESOLUTION), that is at most 2 cells.
_FLOAT32_EPS = 1.1920929e-7
BOX_SLACK_CELLS = 2  # the most cells the slack adds on each side of a box


@wp.func
def cell_margin(u: float) -> float:
    return 1.0e-3 + 4.0 * _FLOAT32_EPS * wp.abs(u)


@wp.func
def cell_floor(u: float) -> int:
    return int(wp.clamp(wp.floor(u), -_CELL_LIMIT, _CELL_LIMIT))


@wp.func
def cell_coord(v: float, inv_cell: float) -> int:
    return cell_floor(v * inv_cell)


@wp.func
def wrap(c: int, dim: int) -> int:
    """c modulo ``dim``, a power of two (a mask: also right for negative c)."""
    return c & (dim - 1)


@wp.func
def bucket(cell: wp.vec3i, group: int, dim: int) -> int:
    x = wrap(cell[0] + group * _GROUP_SHIFT_X, dim)
    y = wrap(cell[1] + group * _GROUP_SHIFT_Y, dim)
    z = wrap(cell[2] + group * _GROUP_SHIFT_Z, dim)
    return (z * dim + y) * dim + x


@wp.kernel(enable_backward=False)
def grid_keys_kernel(points: wp.array(dtype=wp.vec4), inv_cell: float, dim: int, keys: wp.array(dtype=wp.int32)):
    """keys[i] = the bucket of point i's (cell, group)."""
    i = wp.tid()
    p = points[i]
    cell = wp.vec3i(cell_coord(p[0], inv_cell), cell_coord(p[1], inv_cell), cell_coord(p[2], inv_cell))
    keys[i] = bucket(cell, int(p[3]), dim)


@wp.kernel(enable_backward=False)
def grid_ranges_kernel(sorted_keys: wp.array(dtype=wp.int32), order: wp.array(dtype=wp.int64),
                       points: wp.array(dtype=wp.vec4), sorted_points: wp.array(dtype=wp.vec4),
                       cell_starts: wp.array(dtype=wp.int32), cell_ends: wp.array(dtype=wp.int32)):
    """Each bucket's range [start, end) of the sorted points (both arrays zeroed beforehand),
    and the points in that order."""
    i = wp.tid()
    key = sorted_keys[i]
    if i == 0 or sorted_keys[i - 1] != key:
        cell_starts[key] = i
    if i == sorted_keys.shape[0] - 1 or sorted_keys[i + 1] != key:
        cell_ends[key] = i + 1
    sorted_points[i] = points[order[i]]


@wp.func
def box_lo(u: wp.vec3, reach: float) -> wp.vec3i:
    """The lowest cell a sphere of radius ``reach`` around ``u`` (both in cell units) overlaps,
    less the rounding slack."""
    return wp.vec3i(cell_floor(u[0] - reach - cell_margin(u[0])), cell_floor(u[1] - reach - cell_margin(u[1])),
                    cell_floor(u[2] - reach - cell_margin(u[2])))


@wp.func
def box_size(u: wp.vec3, reach: float, lo: wp.vec3i, dim: int) -> wp.vec3i:
    """Cells per axis of that sphere's box, at most ``dim`` (more would revisit buckets).

    The searches skip a cell by its distance to the query, so a box wider than ``dim`` cells
    would skip buckets that hold points of its clipped cells: callers size the grid so that
    2 reach + 2 + 2 ``BOX_SLACK_CELLS`` <= ``dim`` (``warpgs.core.ops.neighbors``)."""
    return wp.vec3i(wp.min(cell_floor(u[0] + reach + cell_margin(u[0])) - lo[0] + 1, dim),
                    wp.min(cell_floor(u[1] + reach + cell_margin(u[1])) - lo[1] + 1, dim),
                    wp.min(cell_floor(u[2] + reach + cell_margin(u[2])) - lo[2] + 1, dim))


@wp.func
def cell_gap(u: float, cell: int) -> float:
    """Distance, in cell units, from coordinate ``u`` (in cell units) to cell ``cell`` along one
    axis, less the rounding slack: a cell holding a point within the radius is never skipped."""
    lo = float(cell)
    return wp.max(wp.max(lo - u, u - (lo + 1.0)) - cell_margin(u), 0.0)


@wp.func
def cell_reach(u: float, cell: int) -> float:
    """Farthest distance, in cell units, from coordinate ``u`` to cell ``cell`` along one axis,
    plus the rounding slack (a cell is skipped as wholly inside a ball only when it is)."""
    lo = float(cell)
    return wp.max(u - lo, lo + 1.0 - u) + cell_margin(u)


KNN_MAX_K = 32  # longest neighbour list a query keeps in its thread's local arrays
_knn_keys = wp.types.vector(length=KNN_MAX_K, dtype=wp.uint64)


@wp.kernel(enable_backward=False)
def knn_kernel(
    points: wp.array(dtype=wp.vec4),
    order: wp.array(dtype=wp.int64),
    cell_starts: wp.array(dtype=wp.int32),
    cell_ends: wp.array(dtype=wp.int32),
    inv_cell: float,
    dim: int,
    queries: wp.array(dtype=wp.vec4),
    query_rows: wp.array(dtype=wp.int64),
    radius: float,
    num_stages: int,
    k: int,
    lanes: int,
    out_idx: wp.array2d(dtype=wp.int64),
    out_d2: wp.array2d(dtype=float),
):
    """The k (<= KNN_MAX_K) nearest points within ``radius``, by (distance, index); -1 / inf padded.

    Launched (Q, lanes): lanes = 1 is a thread per query; lanes = ``WARP_LANES`` (CUDA, few
    queries) a warp per query whose lanes take every 32nd cell of the search box, each keeping
    its own sorted list, merged at the end by ``group_min`` over (distance, index) keys: few
    queries would otherwise leave the GPU idle behind a handful of long, latency-bound loops.

    ``points`` (x, y, z, group) lie in the grid's sorted order and ``order`` maps them back
    to the caller's indices. The queries come in cell order too and query t fills output row
    ``query_rows[t]``: neighbouring threads search the same cells, so their loops run alike
    and their candidate reads are shared. The sorted lists live in local arrays and reach the
    output row once, at the end.

    The search grows through ``num_stages`` radii radius / 2^(num_stages-1), ..., radius and
    stops at the first that holds >= k points: those k are then the nearest within
    ``radius`` too (every point outside lies farther), so the result is exact while dense
    regions scan only a small ball. A stage that ends below k has kept every point of its
    ball, so the next one adds only the points of its shell. A stage is skipped when the
    count found so far (taken as at least one) could not reach k even growing with the volume (x8 per
    doubling).
    """
    t, lane = wp.tid()
    row = query_rows[t]
    query = queries[t]
    p = wp.vec3(query[0], query[1], query[2])
    u = p * inv_cell  # the query in cell units
    group = int(query[3])
    keys = _knn_keys()  # order_key(distance^2, index), ascending
    rho = radius
    for s in range(num_stages - 1):
        rho *= 0.5
    count = int(0)
    found = int(0)  # points of the query's lanes within the radius of the last stage scanned
    inner2 = float(-1.0)  # that radius squared: its points are in the lists already
    worst = wp.uint64(0)  # the k-th key once the list is full (a stage that ends below k leaves it so)
    worst_d2 = float(wp.inf)  # its distance^2
    stage = int(0)
    while stage < num_stages:
        last = stage == num_stages - 1
        if last:
            rho = radius
        r2 = rho * rho
        inside = int(0)
        lo = box_lo(u, rho * inv_cell)
        size = box_size(u, rho * inv_cell, lo, dim)
        reach2 = (rho * inv_cell) * (rho * inv_cell)
        inner_reach2 = inner2 * inv_cell * inv_cell  # cells wholly within it were scanned already
        # The box's cells in x-fastest order, numbered by c: lane l takes those with c = l mod
        # lanes. Slabs, rows and cells out of reach of the sphere are skipped (the box holds
        # ~6x the sphere's volume, mostly in its corners), c advancing as if they were seen.
        c = int(0)
        for iz in range(size[2]):
            gz = cell_gap(u[2], lo[2] + iz)
            if gz * gz > reach2:
                c += size[0] * size[1]
                continue
            fz = cell_reach(u[2], lo[2] + iz)
            for iy in range(size[1]):
                gy = cell_gap(u[1], lo[1] + iy)
                if gy * gy + gz * gz > reach2:
                    c += size[0]
                    continue
                fy = cell_reach(u[1], lo[1] + iy)
                # This lane's cells of the row only: a lane stepping over all of them would run
                # the whole box's loop for 1/lanes of its reads (the warp's searches of a few
                # queries into dense levels were 40x slower in 7 stages than in 4).
                first = (lane - c) & (lanes - 1)  # the row's first cell with c = lane mod lanes
                c += size[0]
                for ix in range(first, size[0], lanes):
                    gx = cell_gap(u[0], lo[0] + ix)
                    if gx * gx + gy * gy + gz * gz > reach2:
                        continue
                    fx = cell_reach(u[0], lo[0] + ix)
                    if fx * fx + fy * fy + fz * fz < inner_reach2:
                        continue
                    b = bucket(wp.vec3i(lo[0] + ix, lo[1] + iy, lo[2] + iz), group, dim)
                    for index in range(cell_starts[b], cell_ends[b]):
                        point = points[index]
                        d2 = wp.length_sq(wp.vec3(point[0], point[1], point[2]) - p)
                        if d2 > r2 or d2 <= inner2 or int(point[3]) != group:
                            continue
                        inside += 1
                        if count == k and d2 > worst_d2:
                            continue
                        key = order_key(d2, int(order[index]))
                        if count == k and key > worst:
                            continue
                        # Insertion into the sorted list: shift larger keys one place right.
                        j = wp.min(count, k - 1)
                        while j > 0 and keys[j - 1] > key:
                            keys[j] = keys[j - 1]
                            j -= 1
                        keys[j] = key
                        count = wp.min(count + 1, k)
                        if count == k:
                            worst = keys[k - 1]
                            worst_d2 = key_distance(worst)
        # Over the query's lanes only (with lanes = 1 a warp holds 32 queries): the same on each
        # of them, so they leave the loop together.
        found += group_sum(inside, lanes)
        if found >= k or last:
            break
        inner2 = r2
        stage += 1
        rho *= 2.0
        # None found says nothing of the next ball: growing from one point, at most the stages
        # that could not reach k are skipped (skipping from none went straight to the last
        # stage, the whole radius over the finest cells).
        projected = wp.max(found, 1)
        while stage < num_stages - 1 and projected * 8 < k:
            stage += 1
            rho *= 2.0
            projected *= 8
    # Merge: the r-th nearest is the least head of the lanes' lists (a lane alone: its list).
    none = wp.uint64(0xFFFFFFFFFFFFFFFF)
    head = int(0)
    for r in range(k):
        key = none
        if head < count:
            key = keys[head]
        best = group_min(key, lanes)
        if best == none:
            if lane == 0:
                out_idx[row, r] = wp.int64(-1)
                out_d2[row, r] = wp.inf
        elif key == best:
            out_idx[row, r] = wp.int64(key_index(key))
            out_d2[row, r] = key_distance(key)
            head += 1


@wp.kernel(enable_backward=False)
def radius_search_kernel(
    points: wp.array(dtype=wp.vec4),
    order: wp.array(dtype=wp.int64),
    cell_starts: wp.array(dtype=wp.int32),
    cell_ends: wp.array(dtype=wp.int32),
    inv_cell: float,
    dim: int,
    queries: wp.array(dtype=wp.vec4),
    radius: float,
    row_splits: wp.array(dtype=wp.int64),
    counts: wp.array2d(dtype=wp.int32),
    out_idx: wp.array(dtype=wp.int64),
):
    """Points within ``radius`` of each query, in one of two passes.

    Count pass (``out_idx`` empty): counts[q, j] = those within radius / 2^j, j = 0 .. J-1
    (J = counts.shape[1]; J = 1: the count alone), each point counted into the smallest of those
    balls that holds it, then summed outwards (``counts`` zeroed beforehand). Fill pass: their
    caller indices into the query's CSR row ``row_splits[q]:row_splits[q+1]`` (in no particular
    order).
    """
    q = wp.tid()
    query = queries[q]
    p = wp.vec3(query[0], query[1], query[2])
    group = int(query[3])
    r2 = radius * radius
    fill = out_idx.shape[0] > 0
    shells = counts.shape[1]
    slot = wp.int64(0)
    if fill:
        slot = row_splits[q]
    n = wp.int64(0)
    u = p * inv_cell
    lo = box_lo(u, radius * inv_cell)
    size = box_size(u, radius * inv_cell, lo, dim)
    reach2 = (radius * inv_cell) * (radius * inv_cell)
    for iz in range(size[2]):
        gz = cell_gap(u[2], lo[2] + iz)
        for iy in range(size[1]):
            gy = cell_gap(u[1], lo[1] + iy)
            for ix in range(size[0]):
                gx = cell_gap(u[0], lo[0] + ix)
                if gx * gx + gy * gy + gz * gz > reach2:
                    continue
                b = bucket(wp.vec3i(lo[0] + ix, lo[1] + iy, lo[2] + iz), group, dim)
                for index in range(cell_starts[b], cell_ends[b]):
                    point = points[index]
                    d2 = wp.length_sq(wp.vec3(point[0], point[1], point[2]) - p)
                    if int(point[3]) != group or d2 > r2:
                        continue
                    if fill:
                        out_idx[slot + n] = order[index]
                        n += wp.int64(1)
                    else:
                        j = int(0)
                        shell2 = 0.25 * r2
                        while j < shells - 1 and d2 <= shell2:
                            j += 1
                            shell2 *= 0.25
                        counts[q, j] = counts[q, j] + 1
    if not fill:
        for j in range(shells - 1):
            inner = shells - 2 - j
            counts[q, inner] = counts[q, inner] + counts[q, inner + 1]
