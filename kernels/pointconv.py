"""Masked continuous-convolution aggregation (paper eq. 11), fused, with a hand-written backward.

For every output point n, with K neighbours ``idx[n, k]`` (-1 = padding) into
the input points, input features ``x`` (P, Cin), kernel weights ``w`` (N, K, Cmid)
from the kernel MLP and masks ``m`` (N, K):

    out[n, c*Cmid + j] = sum_k m[n,k] x[idx[n,k], c] w[n,k,j] / max(sum_k m[n,k], eps)

Padded neighbours are skipped: their ``m`` and ``w`` have no effect and zero
gradient. Neither the gathered (N, K, Cin) features nor the (N, K, Cin, Cmid)
product is ever stored. Kernels are generic over float32 / float64.
"""

from typing import Any

import warp as wp

__all__ = ["aggregate_forward_kernel", "aggregate_backward_x_kernel", "aggregate_backward_wm_kernel"]


@wp.kernel(enable_backward=False)
def aggregate_forward_kernel(
    x: wp.array2d(dtype=Any),
    w: wp.array3d(dtype=Any),
    idx: wp.array2d(dtype=wp.int64),
    m: wp.array2d(dtype=Any),
    eps: float,
    out: wp.array2d(dtype=Any),
    denom: wp.array(dtype=Any),
):
    """One thread per output (n, c*Cmid + j): a scalar float64 sum over the K neighbours.

    Neighbouring threads share n (and c), so idx, m, w and x rows are read once per
    warp from cache and the stores are coalesced; the accumulator stays in a
    register. Thread (n, 0) also stores max(sum_k m[n,k], eps) for the backward.
    """
    n, o = wp.tid()
    num_k = idx.shape[1]
    cmid = w.shape[2]
    c = o / cmid
    j = o - c * cmid
    acc = wp.float64(0.0)
    s = wp.float64(0.0)
    for kk in range(num_k):
        i = idx[n, kk]
        if i >= wp.int64(0):
            mk = wp.float64(m[n, kk])
            s += mk
            acc += mk * wp.float64(x[i, c]) * wp.float64(w[n, kk, j])
    d = wp.max(s, wp.float64(eps))
    out[n, o] = type(out[0, 0])(acc / d)
    if o == 0:
        denom[n] = type(denom[0])(d)


@wp.kernel(enable_backward=False)
def aggregate_backward_x_kernel(
    grad_out: wp.array2d(dtype=Any),
    w: wp.array3d(dtype=Any),
    idx: wp.array2d(dtype=wp.int64),
    m: wp.array2d(dtype=Any),
    denom: wp.array(dtype=Any),
    grad_x: wp.array2d(dtype=Any),
):
    """One thread per (n, k, c): grad_x[idx[n,k], c] += m[n,k]/denom[n] * sum_j grad_out[n, c*Cmid+j] w[n,k,j]."""
    n, kk, c = wp.tid()
    i = idx[n, kk]
    if i < wp.int64(0):
        return
    cmid = w.shape[2]
    acc = type(denom[0])(0.0)
    for j in range(cmid):
        acc += grad_out[n, c * cmid + j] * w[n, kk, j]
    wp.atomic_add(grad_x, int(i), c, m[n, kk] / denom[n] * acc)


@wp.kernel(enable_backward=False)
def aggregate_backward_wm_kernel(
    grad_out: wp.array2d(dtype=Any),
    grad_dot_out: wp.array(dtype=Any),
    x: wp.array2d(dtype=Any),
    w: wp.array3d(dtype=Any),
    idx: wp.array2d(dtype=wp.int64),
    m: wp.array2d(dtype=Any),
    denom: wp.array(dtype=Any),
    eps: float,
    grad_w: wp.array3d(dtype=Any),
    grad_m: wp.array2d(dtype=Any),
):
    """One thread per (n, k): gradients of w[n, k, :] and m[n, k].

    With A = sum_k m x w (the numerator) and D = max(sum_k m, eps),
    d out / d m[n,k] = x w / D - [sum m > eps] out / D, so
    grad_m = (sum_{c,j} g x w - [D > eps] sum_{c,j} g out) / D, where
    ``grad_dot_out[n]`` = sum_{c,j} g out.
    """
    n, kk = wp.tid()
    cmid = w.shape[2]
    cin = x.shape[1]
    i = idx[n, kk]
    zero = type(denom[0])(0.0)
    if i < wp.int64(0):
        for j in range(cmid):
            grad_w[n, kk, j] = zero
        grad_m[n, kk] = zero
        return
    d = denom[n]
    mk = m[n, kk]
    dm = zero
    for j in range(cmid):
        acc = zero
        for c in range(cin):
            acc += grad_out[n, c * cmid + j] * x[i, c]
        grad_w[n, kk, j] = mk * acc / d
        dm += w[n, kk, j] * acc
    if d > type(d)(eps):
        dm -= grad_dot_out[n]
    grad_m[n, kk] = dm / d
