"""Masked continuous-convolution aggregation (paper eq. 11), fused, with a hand-written backward.

For every output point n, with K neighbours ``idx[n, k]`` (-1 = padding) into
the input points, input features ``x`` (P, Cin), kernel weights ``w`` (N, K, Cmid)
from the kernel MLP and masks ``m`` (N, K):

    out[n, c*Cmid + j] = sum_k m[n,k] x[idx[n,k], c] w[n,k,j] / max(sum_k m[n,k], eps)

Padded neighbours are skipped: their ``m`` and ``w`` have no effect and zero
gradient. Neither the gathered (N, K, Cin) features nor the (N, K, Cin, Cmid)
product is ever stored. Kernels are generic over float32 / float64.

Two layouts of the same sums: a thread per (n, c) (``aggregate_forward_kernel`` and the two
backward kernels), laid out for a GPU warp's coalesced reads; and a thread per output row n
(``aggregate_forward_rows_kernel``, ``aggregate_backward_rows_kernel``) for Warp's one-thread CPU
backend, where a launch's threads run one after another: each row reads its idx, m and w once,
keeps its sums in registers and branches over padding (no warp to diverge): 1.4-1.9x faster
than the (n, c) layout there.
"""

from typing import Any

import warp as wp

from .collectives import group_sum

__all__ = ["aggregate_forward_kernel", "aggregate_backward_x_kernel", "aggregate_backward_wm_kernel",
           "aggregate_forward_rows_kernel", "aggregate_backward_rows_kernel"]


@wp.func
def block_of_four(start: int, count: int):
    """Indices start .. start+3, those past count - 1 clamped to it (a block's tail: the
    caller masks or skips them)."""
    return wp.vec4i(start, wp.min(start + 1, count - 1), wp.min(start + 2, count - 1), wp.min(start + 3, count - 1))


@wp.func
def padded_product(i: wp.int64, mk: Any, xv: Any):
    """m x for a real neighbour, 0 for padding (a select, so a padded slot's NaN never leaks)."""
    return wp.where(i >= wp.int64(0), mk * xv, type(mk)(0.0))


@wp.func
def padded_weight(i: wp.int64, wk: Any):
    """w for a real neighbour, 0 for padding (a select, as above)."""
    return wp.where(i >= wp.int64(0), wk, type(wk)(0.0))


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
    """One thread per (n, c): the Cmid outputs out[n, c*Cmid : (c+1)*Cmid], four at a time.

    A warp's lanes share n and read 32 consecutive channels of each neighbour's row
    (coalesced); idx, m and w are broadcast. Four neighbours per iteration, branch-free,
    so their gathers are in flight together. The mask sum comes with the first block of
    four j (its loads are there anyway); thread (n, 0) stores max(sum_k m, eps).
    """
    n, c = wp.tid()
    num_k = idx.shape[1]
    cmid = w.shape[2]
    zero = type(out[0, 0])(0.0)
    s = zero
    d = zero
    for jb in range(0, cmid, 4):
        js = block_of_four(jb, cmid)
        j1 = js[1]
        j2 = js[2]
        j3 = js[3]
        a0 = zero
        a1 = zero
        a2 = zero
        a3 = zero
        for kk in range(0, num_k, 4):
            ks = block_of_four(kk, num_k)
            k1 = ks[1]
            k2 = ks[2]
            k3 = ks[3]
            i0 = idx[n, kk]
            # Slots past K (clamped copies in the last group) count as padding.
            i1 = wp.where(kk + 1 < num_k, idx[n, k1], wp.int64(-1))
            i2 = wp.where(kk + 2 < num_k, idx[n, k2], wp.int64(-1))
            i3 = wp.where(kk + 3 < num_k, idx[n, k3], wp.int64(-1))
            m0 = m[n, kk]
            m1 = m[n, k1]
            m2 = m[n, k2]
            m3 = m[n, k3]
            if jb == 0:
                s += padded_weight(i0, m0) + padded_weight(i1, m1) + padded_weight(i2, m2) + padded_weight(i3, m3)
            f0 = padded_product(i0, m0, x[wp.max(i0, wp.int64(0)), c])
            f1 = padded_product(i1, m1, x[wp.max(i1, wp.int64(0)), c])
            f2 = padded_product(i2, m2, x[wp.max(i2, wp.int64(0)), c])
            f3 = padded_product(i3, m3, x[wp.max(i3, wp.int64(0)), c])
            a0 += (f0 * padded_weight(i0, w[n, kk, jb]) + f1 * padded_weight(i1, w[n, k1, jb])
                   + f2 * padded_weight(i2, w[n, k2, jb]) + f3 * padded_weight(i3, w[n, k3, jb]))
            a1 += (f0 * padded_weight(i0, w[n, kk, j1]) + f1 * padded_weight(i1, w[n, k1, j1])
                   + f2 * padded_weight(i2, w[n, k2, j1]) + f3 * padded_weight(i3, w[n, k3, j1]))
            a2 += (f0 * padded_weight(i0, w[n, kk, j2]) + f1 * padded_weight(i1, w[n, k1, j2])
                   + f2 * padded_weight(i2, w[n, k2, j2]) + f3 * padded_weight(i3, w[n, k3, j2]))
            a3 += (f0 * padded_weight(i0, w[n, kk, j3]) + f1 * padded_weight(i1, w[n, k1, j3])
                   + f2 * padded_weight(i2, w[n, k2, j3]) + f3 * padded_weight(i3, w[n, k3, j3]))
        if jb == 0:
            d = wp.max(s, type(s)(eps))
            if c == 0:
                denom[n] = d
        base = c * cmid + jb
        out[n, base] = a0 / d
        if jb + 1 < cmid:
            out[n, base + 1] = a1 / d
        if jb + 2 < cmid:
            out[n, base + 2] = a2 / d
        if jb + 3 < cmid:
            out[n, base + 3] = a3 / d


@wp.kernel(enable_backward=False)
def aggregate_backward_x_kernel(
    grad_out: wp.array2d(dtype=Any),
    w: wp.array3d(dtype=Any),
    idx: wp.array2d(dtype=wp.int64),
    m: wp.array2d(dtype=Any),
    denom: wp.array(dtype=Any),
    grad_x: wp.array2d(dtype=Any),
):
    """One thread per (n, c): grad_x[idx[n,k], c] += m[n,k]/denom[n] * sum_j grad_out[n, c*Cmid+j] w[n,k,j].

    grad_out[n, c*Cmid + j] does not depend on k: read four at a time, once, then one atomic
    per neighbour (per block of four j). A warp's lanes share n, so each neighbour's atomics
    hit consecutive channels of one row.
    """
    n, c = wp.tid()
    num_k = idx.shape[1]
    cmid = w.shape[2]
    zero = type(denom[0])(0.0)
    inv_d = type(denom[0])(1.0) / denom[n]
    base = c * cmid
    for jb in range(0, cmid, 4):
        js = block_of_four(jb, cmid)
        j1 = js[1]
        j2 = js[2]
        j3 = js[3]
        g0 = grad_out[n, base + jb]
        g1 = wp.where(jb + 1 < cmid, grad_out[n, base + j1], zero)
        g2 = wp.where(jb + 2 < cmid, grad_out[n, base + j2], zero)
        g3 = wp.where(jb + 3 < cmid, grad_out[n, base + j3], zero)
        for kk in range(num_k):
            i = idx[n, kk]
            if i >= wp.int64(0):
                acc = g0 * w[n, kk, jb] + g1 * w[n, kk, j1] + g2 * w[n, kk, j2] + g3 * w[n, kk, j3]
                wp.atomic_add(grad_x, int(i), c, m[n, kk] * inv_d * acc)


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
    lanes: int,
    grad_w: wp.array3d(dtype=Any),
    grad_m: wp.array2d(dtype=Any),
):
    """Gradients of w[n, k, :] and m[n, k], launched (N, K, lanes): thread (n, k, l) owns the
    Cmid / lanes consecutive j from l * Cmid / lanes and sums over the channels for four of
    them per pass (each x[idx[n,k], c] read once per four outputs). The lanes of a neighbour
    are adjacent and meet in ``group_sum`` for grad_m; lanes = 1 (CPU, and CUDA at Cmid = 4)
    is one thread per (n, k), whose warp's lanes then share the row grad_out[n].

    With A = sum_k m x w (the numerator) and D = max(sum_k m, eps),
    d out / d m[n,k] = x w / D - [sum m > eps] out / D, so
    grad_m = (sum_{c,j} g x w - [D > eps] sum_{c,j} g out) / D, where
    ``grad_dot_out[n]`` = sum_{c,j} g out.
    """
    n, kk, lane = wp.tid()
    cmid = w.shape[2]
    cin = x.shape[1]
    i = idx[n, kk]
    row = wp.max(i, wp.int64(0))  # padded slots compute on row 0 and store zeros
    real = i >= wp.int64(0)
    zero = type(denom[0])(0.0)
    d = denom[n]
    mk = m[n, kk]
    per_lane = cmid // lanes
    j_end = (lane + 1) * per_lane
    dm = zero
    for jb in range(lane * per_lane, j_end, 4):
        js = block_of_four(jb, j_end)
        j1 = js[1]
        j2 = js[2]
        j3 = js[3]
        s0 = zero
        s1 = zero
        s2 = zero
        s3 = zero
        for c in range(cin):
            xv = x[row, c]
            base = c * cmid
            s0 += grad_out[n, base + jb] * xv
            s1 += grad_out[n, base + j1] * xv
            s2 += grad_out[n, base + j2] * xv
            s3 += grad_out[n, base + j3] * xv
        # j1..j3 clamp to the last j of the lane past its end: duplicates, not stored.
        grad_w[n, kk, jb] = wp.where(real, mk * s0 / d, zero)
        dm += w[n, kk, jb] * s0
        if jb + 1 < j_end:
            grad_w[n, kk, j1] = wp.where(real, mk * s1 / d, zero)
            dm += w[n, kk, j1] * s1
        if jb + 2 < j_end:
            grad_w[n, kk, j2] = wp.where(real, mk * s2 / d, zero)
            dm += w[n, kk, j2] * s2
        if jb + 3 < j_end:
            grad_w[n, kk, j3] = wp.where(real, mk * s3 / d, zero)
            dm += w[n, kk, j3] * s3
    dm = group_sum(dm, lanes)  # every lane of the neighbour reaches it (no early return)
    if lane == 0:
        if d > type(d)(eps):
            dm -= grad_dot_out[n]
        grad_m[n, kk] = wp.where(real, dm / d, zero)


@wp.kernel(enable_backward=False)
def aggregate_forward_rows_kernel(
    x: wp.array2d(dtype=Any),
    w: wp.array3d(dtype=Any),
    idx: wp.array2d(dtype=wp.int64),
    m: wp.array2d(dtype=Any),
    eps: float,
    out: wp.array2d(dtype=Any),
    denom: wp.array(dtype=Any),
):
    """One thread per row n (the CPU layout): out[n, :] and denom[n], four j at a time per channel."""
    n = wp.tid()
    num_k = idx.shape[1]
    cmid = w.shape[2]
    zero = type(out[0, 0])(0.0)
    s = zero
    for kk in range(num_k):
        if idx[n, kk] >= wp.int64(0):
            s += m[n, kk]
    d = wp.max(s, type(s)(eps))
    denom[n] = d
    inv_d = type(s)(1.0) / d
    for jb in range(0, cmid, 4):
        js = block_of_four(jb, cmid)
        j1 = js[1]
        j2 = js[2]
        j3 = js[3]
        for c in range(x.shape[1]):
            a0 = zero
            a1 = zero
            a2 = zero
            a3 = zero
            for kk in range(num_k):
                i = idx[n, kk]
                if i >= wp.int64(0):
                    f = m[n, kk] * x[i, c]
                    a0 += f * w[n, kk, jb]
                    a1 += f * w[n, kk, j1]
                    a2 += f * w[n, kk, j2]
                    a3 += f * w[n, kk, j3]
            base = c * cmid + jb
            out[n, base] = a0 * inv_d
            if jb + 1 < cmid:
                out[n, base + 1] = a1 * inv_d
            if jb + 2 < cmid:
                out[n, base + 2] = a2 * inv_d
            if jb + 3 < cmid:
                out[n, base + 3] = a3 * inv_d


@wp.kernel(enable_backward=False)
def aggregate_backward_rows_kernel(
    grad_out: wp.array2d(dtype=Any),
    grad_dot_out: wp.array(dtype=Any),
    x: wp.array2d(dtype=Any),
    w: wp.array3d(dtype=Any),
    idx: wp.array2d(dtype=wp.int64),
    m: wp.array2d(dtype=Any),
    denom: wp.array(dtype=Any),
    eps: float,
    grad_x: wp.array2d(dtype=Any),
    grad_w: wp.array3d(dtype=Any),
    grad_m: wp.array2d(dtype=Any),
):
    """One thread per row n (the CPU layout): all three gradients in one pass over its neighbours.

    For neighbour k and four j at a time, one sweep over the channels reads each x[idx[n,k], c]
    and grad_out[n, c*Cmid + j] once for both grad_x (sum_j g w) and grad_w (sum_c g x); grad_m
    as in ``aggregate_backward_wm_kernel``. grad_x must start at zero (rows meet in it).
    """
    n = wp.tid()
    num_k = idx.shape[1]
    cmid = w.shape[2]
    zero = type(denom[0])(0.0)
    d = denom[n]
    inv_d = type(d)(1.0) / d
    for kk in range(num_k):
        i = idx[n, kk]
        if i < wp.int64(0):
            for j in range(cmid):
                grad_w[n, kk, j] = zero
            grad_m[n, kk] = zero
            continue
        scale = m[n, kk] * inv_d
        dm = zero
        for jb in range(0, cmid, 4):
            js = block_of_four(jb, cmid)
            j1 = js[1]
            j2 = js[2]
            j3 = js[3]
            # j past Cmid - 1 (clamped copies) weigh 0 in grad_x and dm and are not stored.
            w0 = w[n, kk, jb]
            w1 = wp.where(jb + 1 < cmid, w[n, kk, j1], zero)
            w2 = wp.where(jb + 2 < cmid, w[n, kk, j2], zero)
            w3 = wp.where(jb + 3 < cmid, w[n, kk, j3], zero)
            s0 = zero
            s1 = zero
            s2 = zero
            s3 = zero
            for c in range(x.shape[1]):
                xv = x[i, c]
                base = c * cmid
                g0 = grad_out[n, base + jb]
                g1 = grad_out[n, base + j1]
                g2 = grad_out[n, base + j2]
                g3 = grad_out[n, base + j3]
                s0 += g0 * xv
                s1 += g1 * xv
                s2 += g2 * xv
                s3 += g3 * xv
                wp.atomic_add(grad_x, int(i), c, scale * (g0 * w0 + g1 * w1 + g2 * w2 + g3 * w3))
            grad_w[n, kk, jb] = scale * s0
            if jb + 1 < cmid:
                grad_w[n, kk, j1] = scale * s1
            if jb + 2 < cmid:
                grad_w[n, kk, j2] = scale * s2
            if jb + 3 < cmid:
                grad_w[n, kk, j3] = scale * s3
            dm += w0 * s0 + w1 * s1 + w2 * s2 + w3 * s3
        if d > type(d)(eps):
            dm -= grad_dot_out[n]
        grad_m[n, kk] = dm * inv_d
