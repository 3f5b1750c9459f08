"""Batched weighted rigid fitting (Kabsch / Umeyama without scale), with a hand-written gradient.

For every segment s, find R (det +1) and t minimising
sum_i w_i |R src_i + t - dst_i|^2 over the points i of s. With weighted
centroids cs, cd and H = sum_i w_i (src_i - cs)(dst_i - cd)^T = U S V^T,
R = V U^T (``wp.svd3`` returns det(U) = det(V) = +1 and a signed smallest
singular value, so this is reflection safe) and t = cd - R cs.

R is the orthogonal polar factor of M = H^T. Its gradient is not taken by
autodiff through svd3 (inaccurate near repeated singular values) but from the
polar-factor formula: M = R P with P = U S U^T, and with
Y_ij = skew(U^T R^T G U)_ij / (s_i + s_j), dL/dM = 2 R U Y U^T.

Segments with fewer than 3 weighted points or a degenerate spread (rank < 2)
fall back to R = I, t = cd - cs. Accumulation and the 3x3 algebra run in
float64 whatever the input precision.
"""

from typing import Any

import warp as wp

__all__ = ["ROWS_PER_THREAD", "rigid_moments_kernel", "rigid_covariance_kernel", "rigid_solve_kernel",
           "rigid_backward_segment_kernel", "rigid_backward_point_kernel"]

DEGENERATE_RATIO = 1.0e-6  # s_1 / s_0 below this: points (nearly) collinear, rotation undefined


@wp.func
def _row3(a: wp.array2d(dtype=Any), i: int):
    return wp.vec3d(wp.float64(a[i, 0]), wp.float64(a[i, 1]), wp.float64(a[i, 2]))


ROWS_PER_THREAD = 32  # moments and covariance: rows one thread sums before its atomic adds


@wp.kernel(enable_backward=False)
def rigid_moments_kernel(
    src: wp.array2d(dtype=Any),
    dst: wp.array2d(dtype=Any),
    weights: wp.array(dtype=Any),
    segment: wp.array(dtype=wp.int64),
    wsum: wp.array(dtype=wp.float64),
    src_sum: wp.array(dtype=wp.vec3d),
    dst_sum: wp.array(dtype=wp.vec3d),
    count: wp.array(dtype=wp.int32),
):
    """Per-segment sums of w, w src, w dst and the number of points with w > 0.

    Thread t sums rows [t, t+1) * ROWS_PER_THREAD and adds its partial sums atomically
    whenever the segment changes: a few segments (objects) receive one atomic per run of
    rows instead of one per row, which would serialise on their totals.
    """
    t = wp.tid()
    n = segment.shape[0]
    begin = t * ROWS_PER_THREAD
    end = wp.min(begin + ROWS_PER_THREAD, n)
    current = int(-1)
    w_acc = wp.float64(0.0)
    s_acc = wp.vec3d()
    d_acc = wp.vec3d()
    c_acc = int(0)
    for i in range(begin, end):
        s = int(segment[i])
        if s != current:
            if current >= 0:
                wp.atomic_add(wsum, current, w_acc)
                wp.atomic_add(src_sum, current, s_acc)
                wp.atomic_add(dst_sum, current, d_acc)
                wp.atomic_add(count, current, c_acc)
            current = s
            w_acc = wp.float64(0.0)
            s_acc = wp.vec3d()
            d_acc = wp.vec3d()
            c_acc = int(0)
        wi = wp.float64(weights[i])
        if wi != wp.float64(0.0):
            w_acc += wi
            s_acc += wi * _row3(src, i)
            d_acc += wi * _row3(dst, i)
            if wi > wp.float64(0.0):
                c_acc += 1
    if current >= 0:
        wp.atomic_add(wsum, current, w_acc)
        wp.atomic_add(src_sum, current, s_acc)
        wp.atomic_add(dst_sum, current, d_acc)
        wp.atomic_add(count, current, c_acc)


@wp.kernel(enable_backward=False)
def rigid_covariance_kernel(
    src: wp.array2d(dtype=Any),
    dst: wp.array2d(dtype=Any),
    weights: wp.array(dtype=Any),
    segment: wp.array(dtype=wp.int64),
    wsum: wp.array(dtype=wp.float64),
    src_sum: wp.array(dtype=wp.vec3d),
    dst_sum: wp.array(dtype=wp.vec3d),
    cov: wp.array(dtype=wp.mat33d),
):
    """H[s] += w_i (src_i - cs)(dst_i - cd)^T, centred first for accuracy; rows summed per thread as above."""
    t = wp.tid()
    n = segment.shape[0]
    begin = t * ROWS_PER_THREAD
    end = wp.min(begin + ROWS_PER_THREAD, n)
    current = int(-1)
    cs = wp.vec3d()
    cd = wp.vec3d()
    acc = wp.mat33d()
    for i in range(begin, end):
        s = int(segment[i])
        if s != current:
            if current >= 0:
                wp.atomic_add(cov, current, acc)
            current = s
            acc = wp.mat33d()
            W = wsum[s]
            if W > wp.float64(0.0):
                cs = src_sum[s] / W
                cd = dst_sum[s] / W
        wi = wp.float64(weights[i])
        if wi != wp.float64(0.0):
            acc += wi * wp.outer(_row3(src, i) - cs, _row3(dst, i) - cd)
    if current >= 0:
        wp.atomic_add(cov, current, acc)


@wp.kernel(enable_backward=False)
def rigid_solve_kernel(
    cov: wp.array(dtype=wp.mat33d),
    wsum: wp.array(dtype=wp.float64),
    src_sum: wp.array(dtype=wp.vec3d),
    dst_sum: wp.array(dtype=wp.vec3d),
    count: wp.array(dtype=wp.int32),
    rot: wp.array3d(dtype=Any),
    trans: wp.array2d(dtype=Any),
    svd_u: wp.array(dtype=wp.mat33d),
    svd_s: wp.array(dtype=wp.vec3d),
    svd_v: wp.array(dtype=wp.mat33d),
    valid: wp.array(dtype=wp.int32),
):
    """One thread per segment: R = V U^T and t = cd - R cs, or the identity fallback."""
    s = wp.tid()
    W = wsum[s]
    cs = wp.vec3d()
    cd = wp.vec3d()
    if W > wp.float64(0.0):
        cs = src_sum[s] / W
        cd = dst_sum[s] / W
    U = wp.mat33d()
    S = wp.vec3d()
    V = wp.mat33d()
    wp.svd3(cov[s], U, S, V)
    R = wp.identity(n=3, dtype=wp.float64)
    ok = 0
    if count[s] >= 3 and S[0] > wp.float64(1.0e-30) and S[1] > wp.float64(DEGENERATE_RATIO) * S[0]:
        R = V * wp.transpose(U)
        ok = 1
    t = cd - R * cs
    for a in range(3):
        for b in range(3):
            rot[s, a, b] = type(rot[0, 0, 0])(R[a, b])
        trans[s, a] = type(trans[0, 0])(t[a])
    svd_u[s] = U
    svd_s[s] = S
    svd_v[s] = V
    valid[s] = ok


@wp.kernel(enable_backward=False)
def rigid_backward_segment_kernel(
    grad_rot: wp.array3d(dtype=Any),
    grad_trans: wp.array2d(dtype=Any),
    wsum: wp.array(dtype=wp.float64),
    src_sum: wp.array(dtype=wp.vec3d),
    svd_u: wp.array(dtype=wp.mat33d),
    svd_s: wp.array(dtype=wp.vec3d),
    svd_v: wp.array(dtype=wp.mat33d),
    valid: wp.array(dtype=wp.int32),
    grad_cov: wp.array(dtype=wp.mat33d),
    grad_cs: wp.array(dtype=wp.vec3d),
    grad_cd: wp.array(dtype=wp.vec3d),
):
    """Per segment: dL/dH, dL/dcs and dL/dcd from dL/dR and dL/dt."""
    s = wp.tid()
    W = wsum[s]
    gt = _row3(grad_trans, s)
    G = wp.mat33d()
    for a in range(3):
        for b in range(3):
            G[a, b] = wp.float64(grad_rot[s, a, b])
    cs = wp.vec3d()
    if W > wp.float64(0.0):
        cs = src_sum[s] / W
    grad_cd[s] = gt
    if valid[s] == 0:
        grad_cov[s] = wp.mat33d()
        grad_cs[s] = -gt
        return
    U = svd_u[s]
    S = svd_s[s]
    V = svd_v[s]
    R = V * wp.transpose(U)
    # t = cd - R cs also depends on R.
    G = G - wp.outer(gt, cs)
    # M = H^T = R P with P = U S U^T, so U is the eigenbasis of the symmetric factor.
    B = wp.transpose(U) * wp.transpose(R) * G * U
    Y = wp.mat33d()
    floor = wp.float64(1.0e-12) * S[0]
    for a in range(3):
        for b in range(3):
            if a != b:
                den = S[a] + S[b]
                if wp.abs(den) < floor:
                    den = wp.where(den < wp.float64(0.0), -floor, floor)
                Y[a, b] = wp.float64(0.5) * (B[a, b] - B[b, a]) / den
    grad_m = wp.float64(2.0) * R * U * Y * wp.transpose(U)
    grad_cov[s] = wp.transpose(grad_m)
    grad_cs[s] = -(wp.transpose(R) * gt)


@wp.kernel(enable_backward=False)
def rigid_backward_point_kernel(
    src: wp.array2d(dtype=Any),
    dst: wp.array2d(dtype=Any),
    weights: wp.array(dtype=Any),
    segment: wp.array(dtype=wp.int64),
    wsum: wp.array(dtype=wp.float64),
    src_sum: wp.array(dtype=wp.vec3d),
    dst_sum: wp.array(dtype=wp.vec3d),
    grad_cov: wp.array(dtype=wp.mat33d),
    grad_cs: wp.array(dtype=wp.vec3d),
    grad_cd: wp.array(dtype=wp.vec3d),
    grad_src: wp.array2d(dtype=Any),
    grad_dst: wp.array2d(dtype=Any),
    grad_weights: wp.array(dtype=Any),
):
    """Per point: chain H and the centroids back to src, dst and the weights.

    H's own dependence on the centroids vanishes (sum_i w_i (src_i - cs) = 0).
    """
    i = wp.tid()
    s = int(segment[i])
    W = wsum[s]
    gs = wp.vec3d()
    gd = wp.vec3d()
    gw = wp.float64(0.0)
    if W > wp.float64(0.0):
        wi = wp.float64(weights[i])
        ps = _row3(src, i) - src_sum[s] / W
        pd = _row3(dst, i) - dst_sum[s] / W
        gH = grad_cov[s]
        gs = wi * (gH * pd) + (wi / W) * grad_cs[s]
        gd = wi * (wp.transpose(gH) * ps) + (wi / W) * grad_cd[s]
        gw = wp.dot(ps, gH * pd) + (wp.dot(grad_cs[s], ps) + wp.dot(grad_cd[s], pd)) / W
    for a in range(3):
        grad_src[i, a] = type(grad_src[0, 0])(gs[a])
        grad_dst[i, a] = type(grad_dst[0, 0])(gd[a])
    grad_weights[i] = type(grad_weights[0])(gw)
