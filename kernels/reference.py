"""Pure-torch twins of the Warp kernels, with the same signatures as the ``warpgs.ops`` functions.

Small, obvious and slow (dense distance matrices, gathered tensors, torch SVD):
the tests feed both versions the same inputs and cotangents and compare
outputs and every input gradient.
"""

from __future__ import annotations

import torch

__all__ = ["knn", "shell_counts", "radius_neighbors", "voxel_clusters", "voxel_pool", "voxel_unpool",
           "masked_pointconv_aggregate", "fit_rigid", "sh_to_rgb", "quat_to_matrix", "render",
           "rendering_contributions"]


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


def shell_counts(points, radius, shells, offsets=None, queries=None, query_offsets=None):
    """(Q, shells) int32: each query's points within radius / 2^j, j = 0 .. shells - 1 (from float64
    distances: a point on a shell's boundary may count where the float32 kernel's does not)."""
    d2 = _masked_d2(points, queries, offsets, query_offsets, radius)
    bounds = radius * 0.5 ** torch.arange(shells, dtype=torch.float64, device=points.device)
    return (d2[:, None, :] <= bounds[None, :, None] ** 2).sum(2).to(torch.int32)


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


_SH_C = (0.28209479177387814, 0.4886025119029199,
         (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396),
         (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
          1.445305721320277, -0.5900435899266435))


def sh_to_rgb(sh, dirs, degree):
    """3DGS SH colour: (N, K, 3) coefficients along unit ``dirs`` (N, 3) -> clamp(rgb + 0.5, 0)."""
    c0, c1, c2, c3 = _SH_C
    x, y, z = dirs[:, 0:1], dirs[:, 1:2], dirs[:, 2:3]
    rgb = c0 * sh[:, 0]
    if degree > 0:
        rgb = rgb - c1 * y * sh[:, 1] + c1 * z * sh[:, 2] - c1 * x * sh[:, 3]
    if degree > 1:
        xx, yy, zz = x * x, y * y, z * z
        rgb = (rgb + c2[0] * x * y * sh[:, 4] + c2[1] * y * z * sh[:, 5] + c2[2] * (2 * zz - xx - yy) * sh[:, 6]
               + c2[3] * x * z * sh[:, 7] + c2[4] * (xx - yy) * sh[:, 8])
    if degree > 2:
        rgb = (rgb + c3[0] * y * (3 * xx - yy) * sh[:, 9] + c3[1] * x * y * z * sh[:, 10]
               + c3[2] * y * (4 * zz - xx - yy) * sh[:, 11] + c3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh[:, 12]
               + c3[4] * x * (4 * zz - xx - yy) * sh[:, 13] + c3[5] * z * (xx - yy) * sh[:, 14]
               + c3[6] * x * (xx - 3 * yy) * sh[:, 15])
    return (rgb + 0.5).clamp_min(0.0)


def quat_to_matrix(q):
    """(..., 4) unnormalised w, x, y, z -> (..., 3, 3)."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    R = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)
    return R.reshape(*q.shape[:-1], 3, 3)


def _composite_weights(means, quats, log_scales, logit_opacities, sh, K, w2c, width, height, sh_degree):
    """Per camera: (weights (P, n) of the n visible Gaussians at the P pixels, their indices, colours, depths)."""
    ys, xs = torch.meshgrid(torch.arange(height, dtype=means.dtype) + 0.5,
                            torch.arange(width, dtype=means.dtype) + 0.5, indexing="ij")
    pix = torch.stack([xs.reshape(-1), ys.reshape(-1)], 1)  # (P, 2)
    for c in range(len(K)):
        R, t = w2c[c, :3, :3].to(means), w2c[c, :3, 3].to(means)
        fx, fy, cx, cy = K[c, 0, 0].to(means), K[c, 1, 1].to(means), K[c, 0, 2].to(means), K[c, 1, 2].to(means)
        p = means @ R.T + t
        z = p[:, 2]
        zs = torch.where(z > 0.01, z, torch.ones_like(z))
        lim_x, lim_y = 1.3 * 0.5 * width / fx, 1.3 * 0.5 * height / fy
        tx = (p[:, 0] / zs).clamp(-lim_x, lim_x)
        ty = (p[:, 1] / zs).clamp(-lim_y, lim_y)
        zero = torch.zeros_like(zs)
        J = torch.stack([fx / zs, zero, -fx * tx / zs, zero, fy / zs, -fy * ty / zs], 1).reshape(-1, 2, 3)
        M = quat_to_matrix(quats) * log_scales.exp()[:, None, :]
        JW = J @ R
        cov = JW @ M @ M.transpose(1, 2) @ JW.transpose(1, 2)
        a, b, d = cov[:, 0, 0] + 0.3, cov[:, 0, 1], cov[:, 1, 1] + 0.3
        det = a * d - b * b
        o = torch.sigmoid(logit_opacities)
        valid = (z > 0.01) & (det > 0) & (o > 1 / 255)
        dets = torch.where(valid, det, torch.ones_like(det))
        conic = torch.stack([d / dets, -b / dets, a / dets], 1)
        mean2d = torch.stack([fx * p[:, 0] / zs + cx, fy * p[:, 1] / zs + cy], 1)
        dirs = means + R.T @ t  # means - camera centre
        col = sh_to_rgb(sh, dirs / dirs.norm(dim=1, keepdim=True), sh_degree)
        order = torch.sort(torch.where(valid, z, torch.full_like(z, float("inf"))), stable=True).indices
        order = order[valid[order]]
        dxy = pix[:, None, :] - mean2d[order][None]  # (P, n, 2)
        cn = conic[order]
        power = (-0.5 * (cn[:, 0] * dxy[..., 0] ** 2 + cn[:, 2] * dxy[..., 1] ** 2)
                 - cn[:, 1] * dxy[..., 0] * dxy[..., 1])
        alpha = torch.minimum(o[order] * torch.exp(power), torch.tensor(0.99, dtype=means.dtype))
        alpha = torch.where((power <= 0) & (alpha >= 1 / 255), alpha, torch.zeros_like(alpha))
        trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha], 1), 1)
        # Compositing stops at the first Gaussian that would take T under 1e-4 (it and all behind are dropped).
        keep = (torch.cumsum((trans[:, 1:] < 1e-4).to(torch.int64), 1) == 0).to(alpha.dtype)
        yield alpha * trans[:, :-1] * keep, order, col[order], z[order]


def render(means, quats, log_scales, logit_opacities, sh, K, w2c, width, height, background=None, sh_degree=None):
    """Dense reference of ``warpgs.render`` for one scene: every pixel against every Gaussian, depth sorted.

    Returns rgb (C, H, W, 3), alpha (C, H, W), expected depth (C, H, W).
    """
    if sh_degree is None:
        sh_degree = int(round(sh.shape[1] ** 0.5)) - 1
    bg = torch.zeros(3, dtype=means.dtype) if background is None else background.to(means)
    rgbs, alphas, depths = [], [], []
    for wgt, _, col, z in _composite_weights(means, quats, log_scales, logit_opacities, sh, K, w2c, width, height,
                                             sh_degree):
        t_final = 1 - wgt.sum(1)  # equals the product of (1 - alpha) over the kept Gaussians
        acc = 1 - t_final
        dsum = wgt @ z
        rgbs.append((wgt @ col + t_final[:, None] * bg).reshape(height, width, 3))
        alphas.append(acc.reshape(height, width))
        depths.append(torch.where(acc > 1e-6, dsum / acc.clamp_min(1e-6),
                                  torch.zeros_like(dsum)).reshape(height, width))
    return torch.stack(rgbs), torch.stack(alphas), torch.stack(depths)


def rendering_contributions(means, quats, log_scales, logit_opacities, sh, K, w2c, width, height, labels, num_objects):
    """Dense reference of ``warpgs.rendering_contributions`` for one scene -> (N, C, M)."""
    gamma = torch.zeros(len(means), len(K), num_objects, dtype=means.dtype)
    for c, (wgt, order, _, _) in enumerate(_composite_weights(means, quats, log_scales, logit_opacities, sh, K, w2c,
                                                              width, height, 0)):
        lab = labels[c].reshape(-1)
        for m in range(num_objects):
            sel = lab == m + 1
            if bool(sel.any()) and len(order):
                gamma[order, c, m] = wgt[sel].amax(0)
    return gamma
