"""Voxel-grid pooling primitives: cell keys, scatter-add into cells, gather back to points.

Pooling averages the points of each occupied (group, cell) into one coarse
point; unpooling copies a coarse value back to every point of its cell. The
two primitives are each other's adjoint: the backward of a scatter-add is a
gather and vice versa, so these kernels serve forward and backward passes.
"""

from typing import Any

import warp as wp

__all__ = ["CELL_BITS", "EXCLUDED_KEY", "voxel_keys_kernel", "scatter_add_kernel", "gather_rows_kernel"]

CELL_BITS = 16  # bits per cell coordinate in a key; the group id takes the top 15 bits
EXCLUDED_KEY = (1 << 63) - 1  # key of a point in group -1 (pooled nowhere): above every real key
_CELL_SHIFT = wp.constant(wp.int64(CELL_BITS))
_CELL_HALF = wp.constant(wp.int64(1 << (CELL_BITS - 1)))
_EXCLUDED = wp.constant(wp.int64(EXCLUDED_KEY))


@wp.kernel(enable_backward=False)
def voxel_keys_kernel(
    points: wp.array2d(dtype=Any),
    groups: wp.array(dtype=wp.int64),
    cell_size: float,
    keys: wp.array(dtype=wp.int64),
):
    """key = group << 48 | (ix + 2^15) << 32 | (iy + 2^15) << 16 | (iz + 2^15), i* = floor(p / cell_size).

    The caller checks that every cell coordinate lies in [-2^15, 2^15) and every group in
    [-1, 2^15); group -1 gets ``EXCLUDED_KEY``, so such points sort after all others.
    """
    i = wp.tid()
    key = groups[i]
    if key < wp.int64(0):
        keys[i] = _EXCLUDED
        return
    for a in range(3):
        cell = wp.int64(wp.floor(wp.float64(points[i, a]) / wp.float64(cell_size)))
        key = (key << _CELL_SHIFT) | (cell + _CELL_HALF)
    keys[i] = key


@wp.kernel(enable_backward=False)
def scatter_add_kernel(values: wp.array2d(dtype=Any), segment: wp.array(dtype=wp.int64), out: wp.array2d(dtype=Any)):
    """out[segment[i], c] += values[i, c]; one thread per (i, c)."""
    i, c = wp.tid()
    wp.atomic_add(out, int(segment[i]), c, values[i, c])


@wp.kernel(enable_backward=False)
def gather_rows_kernel(values: wp.array2d(dtype=Any), segment: wp.array(dtype=wp.int64), out: wp.array2d(dtype=Any)):
    """out[i, c] = values[segment[i], c]; one thread per (i, c)."""
    i, c = wp.tid()
    out[i, c] = values[int(segment[i]), c]
