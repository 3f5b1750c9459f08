"""Torch-facing point operations over the Warp kernels in ``warpgs.kernels``, one module per kernel
module of the same stem.

Each op validates its inputs, launches on torch's stream, and (where it has
a gradient) is a ``torch.autograd.Function`` whose backward runs the
hand-written adjoint kernels. ``warpgs.kernels.reference`` holds the
pure-torch twins with the same signatures.

- ``neighbors``: :func:`knn`, :func:`knn_stages`, :func:`knn_grid`, :func:`radius_neighbors`: grouped
  cell-grid neighbour search (one sort per grid, which several knn searches of one point set may share).
- ``voxel``: :func:`voxel_clusters`, :func:`voxel_pool`, :func:`voxel_unpool`: grid pooling.
- ``pointconv``: :func:`masked_pointconv_aggregate`: the fused masked PointConv sum (paper eq. 11).
- ``rigid``: :func:`fit_rigid`: batched weighted Kabsch with a polar-factor gradient.
"""

from .neighbors import KnnGrid, knn, knn_grid, knn_stages, radius_neighbors
from .pointconv import masked_pointconv_aggregate
from .rigid import fit_rigid
from .voxel import voxel_clusters, voxel_pool, voxel_unpool

__all__ = ["KnnGrid", "knn", "knn_grid", "knn_stages", "radius_neighbors", "voxel_clusters", "voxel_pool",
           "voxel_unpool", "masked_pointconv_aggregate", "fit_rigid"]
