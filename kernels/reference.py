"""Pure-torch twins of the Warp kernels, with the same signatures as the ``warpgs.ops`` functions.

Small, obvious and slow (dense distance matrices, gathered tensors, torch SVD):
the tests feed both versions the same inputs and cotangents and compare
outputs and every input gradient.
"""

from __future__ import annotations

import torch

__all__ = ["knn", "radius_neighbors", "voxel_clusters", "voxel_pool", "voxel_unpool",
           "masked_pointconv_aggregate", "fit_rigid"]


def _groups(n: int, offsets: torch.Tensor | None, device) -> torch.Tensor:
    if offsets is None:
        return torch.zeros(n, dtype=torch.int64, device=device)
    return torch.repeat_interleave(torch.arange(len(offsets) - 1, device=device), offsets.diff())


def _masked_d2(points, k_queries, offsets, query_offsets, radius):
    queries = points if k_queries is None else k_queries
    qo = offsets if k_queries is None else query_offsets
    d2 = torch.cdist(queries.double(), points.double()) ** 2
    same = _groups(len(queries), qo, points.device)[:, None] == _groups(len(points), offsets, points.device)[None]
    return torch.where(same & (d2 <= radius * radius), d2, torch.full_like(d2, float("inf")))


def knn(points, k, radius, offsets=None, queries=None, query_offsets=None):
    """Brute-force k nearest within ``radius``, sorted by (distance, index); -1 / inf padded."""
    d2 = _masked_d2(points, queries, offsets, query_offsets, radius)
    kk = min(k, d2.shape[1])
    # Stable sort by distance keeps index order among ties.
    order = torch.sort(d2, dim=1, stable=True).indices[:, :kk]
    vals = torch.gather(d2, 1, order)
    idx = torch.where(torch.isfinite(vals), order, torch.full_like(order, -1))
    pad = k - kk
    idx = torch.nn.functional.pad(idx, (0, pad), value=-1)
    vals = torch.nn.functional.pad(vals, (0, pad), value=float("inf"))
    return idx, vals.float()


def radius_neighbors(points, radius, offsets=None, queries=None, query_offsets=None):
    """All neighbours within ``radius`` as CSR (idx, row_splits), each row in index order."""
    d2 = _masked_d2(points, queries, offsets, query_offsets, radius)
    hit = torch.isfinite(d2)
    row_splits = torch.cat([torch.zeros(1, dtype=torch.int64, device=points.device), hit.sum(1).cumsum(0)])
    return torch.nonzero(hit)[:, 1], row_splits


def voxel_clusters(points, cell_size, groups=None):
    """Cluster id of every point: one cluster per occupied (group, cell), ordered by (group, cell)."""
    cells = torch.floor(points.double() / cell_size).long()
    g = torch.zeros(len(points), dtype=torch.int64, device=points.device) if groups is None else groups
    keys = torch.cat([g[:, None], cells], dim=1)
    uniq, inverse = torch.unique(keys, dim=0, return_inverse=True)
    return inverse, len(uniq)


def voxel_pool(values, cluster, num_clusters):
    """Mean of ``values`` (N, C) over each cluster -> (num_clusters, C)."""
    sums = torch.zeros(num_clusters, values.shape[1], dtype=values.dtype, device=values.device)
    sums = sums.index_add(0, cluster, values)
    counts = torch.bincount(cluster, minlength=num_clusters).clamp_min(1).to(values.dtype)
    return sums / counts[:, None]


def voxel_unpool(coarse, cluster):
    """Copy each cluster's row back to its points -> (N, C)."""
    return coarse[cluster]


def masked_pointconv_aggregate(x, w, idx, m, eps=1e-6):
    """Gather + einsum form of paper eq. 11 (materialises (N, K, Cin))."""
    valid = idx >= 0
    safe = idx.clamp_min(0)
    mv = torch.where(valid, m, torch.zeros_like(m))
    xg = x[safe]  # (N, K, Cin)
    num = torch.einsum("nk,nkc,nkj->ncj", mv, xg, torch.where(valid[..., None], w, torch.zeros_like(w)))
    den = mv.sum(1).clamp_min(eps)
    return (num / den[:, None, None]).reshape(len(idx), -1)


def fit_rigid(src, dst, segment_ids, num_segments, weights=None):
    """Weighted Kabsch per segment with torch SVD; identity fallback like the kernel."""
    if weights is None:
        weights = torch.ones(len(src), dtype=src.dtype, device=src.device)
    Rs, ts = [], []
    eye = torch.eye(3, dtype=src.dtype, device=src.device)
    for s in range(num_segments):
        sel = segment_ids == s
        w = weights[sel]
        W = w.sum()
        if W <= 0:
            Rs.append(eye)
            ts.append(torch.zeros(3, dtype=src.dtype, device=src.device))
            continue
        cs = (w[:, None] * src[sel]).sum(0) / W
        cd = (w[:, None] * dst[sel]).sum(0) / W
        H = ((src[sel] - cs) * w[:, None]).T @ (dst[sel] - cd)
        U, S, Vh = torch.linalg.svd(H)
        if int((w > 0).sum()) < 3 or S[0] <= 1e-30 or S[1] <= 1e-6 * S[0]:
            R = eye
        else:
            d = torch.sign(torch.linalg.det(Vh.T @ U.T))
            D = torch.diag(torch.stack([torch.ones_like(d), torch.ones_like(d), d]))
            R = Vh.T @ D @ U.T
        Rs.append(R)
        ts.append(cd - R @ cs)
    return torch.stack(Rs), torch.stack(ts)
