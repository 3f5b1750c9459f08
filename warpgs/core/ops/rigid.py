"""Batched weighted rigid fits (Kabsch / Umeyama, no scale), :func:`fit_rigid`, over the Warp kernels in
``warpgs.kernels.rigid``, with their hand-written polar-factor gradient. Its torch twin:
``warpgs.kernels.reference.fit_rigid``.
"""

from __future__ import annotations

import torch
import warp as wp

from ...kernels import rigid
from ...kernels.launch import launch
from ...utils.bridge import kernel_arg, torch_stream, typed_kernel
from ...utils.checks import check_int, check_tensor, checked_range
from ._common import FLOATS

__all__ = ["fit_rigid"]


def _point_args(src, dst, weights, segment_ids) -> dict:
    """The rigid-fit kernels' point parameters."""
    return {"src": kernel_arg(src), "dst": kernel_arg(dst), "weights": kernel_arg(weights),
            "segment": kernel_arg(segment_ids)}


def _sum_args(wsum, src_sum, dst_sum) -> dict:
    """The rigid-fit kernels' per-segment weight and weighted point sums."""
    return {"wsum": kernel_arg(wsum), "src_sum": kernel_arg(src_sum, wp.vec3d),
            "dst_sum": kernel_arg(dst_sum, wp.vec3d)}


def _svd_args(svd_u, svd_s, svd_v, valid) -> dict:
    """The rigid solve's SVD factors and validity, which its adjoint reads."""
    return {"svd_u": kernel_arg(svd_u, wp.mat33d), "svd_s": kernel_arg(svd_s, wp.vec3d),
            "svd_v": kernel_arg(svd_v, wp.mat33d), "valid": kernel_arg(valid)}


class _FitRigid(torch.autograd.Function):
    @staticmethod
    def forward(ctx, src, dst, weights, segment_ids, num_segments):
        dev, dt = src.device, src.dtype
        f64 = dict(dtype=torch.float64, device=dev)
        wsum = torch.zeros(num_segments, **f64)
        src_sum = torch.zeros(num_segments, 3, **f64)
        dst_sum = torch.zeros(num_segments, 3, **f64)
        count = torch.zeros(num_segments, dtype=torch.int32, device=dev)
        cov = torch.zeros(num_segments, 3, 3, **f64)
        R = torch.empty(num_segments, 3, 3, dtype=dt, device=dev)
        t = torch.empty(num_segments, 3, dtype=dt, device=dev)
        svd_u, svd_v = torch.empty(num_segments, 3, 3, **f64), torch.empty(num_segments, 3, 3, **f64)
        svd_s = torch.empty(num_segments, 3, **f64)
        valid = torch.empty(num_segments, dtype=torch.int32, device=dev)
        point_args = _point_args(src, dst, weights, segment_ids)
        sums = _sum_args(wsum, src_sum, dst_sum)
        with torch_stream(dev) as wd:
            if len(src):
                threads = -(-len(src) // rigid.ROWS_PER_THREAD)
                launch(typed_kernel(rigid.rigid_moments_kernel, src.dtype), dim=threads, inputs=point_args,
                       outputs={**sums, "count": kernel_arg(count)}, device=wd)
                launch(typed_kernel(rigid.rigid_covariance_kernel, src.dtype), dim=threads,
                       inputs={**point_args, **sums}, outputs={"cov": kernel_arg(cov, wp.mat33d)}, device=wd)
            svd = _svd_args(svd_u, svd_s, svd_v, valid)
            launch(typed_kernel(rigid.rigid_solve_kernel, src.dtype), dim=num_segments,
                   inputs={"cov": kernel_arg(cov, wp.mat33d), **sums, "count": kernel_arg(count)},
                   outputs={"rot": kernel_arg(R), "trans": kernel_arg(t), **svd}, device=wd)
        ctx.save_for_backward(src, dst, weights, segment_ids, wsum, src_sum, dst_sum, svd_u, svd_s, svd_v, valid)
        return R, t

    @staticmethod
    def backward(ctx, grad_R, grad_t):
        src, dst, weights, segment_ids, wsum, src_sum, dst_sum, svd_u, svd_s, svd_v, valid = ctx.saved_tensors
        s = len(wsum)
        grad_R = torch.zeros(s, 3, 3, dtype=src.dtype, device=src.device) if grad_R is None else grad_R.contiguous()
        grad_t = torch.zeros(s, 3, dtype=src.dtype, device=src.device) if grad_t is None else grad_t.contiguous()
        f64 = dict(dtype=torch.float64, device=src.device)
        grad_cov, grad_cs, grad_cd = torch.empty(s, 3, 3, **f64), torch.empty(s, 3, **f64), torch.empty(s, 3, **f64)
        grad_src, grad_dst, grad_w = torch.empty_like(src), torch.empty_like(dst), torch.empty_like(weights)
        seg_grads = {"grad_cov": kernel_arg(grad_cov, wp.mat33d), "grad_cs": kernel_arg(grad_cs, wp.vec3d),
                     "grad_cd": kernel_arg(grad_cd, wp.vec3d)}
        sums = _sum_args(wsum, src_sum, dst_sum)
        with torch_stream(src.device) as wd:
            launch(typed_kernel(rigid.rigid_backward_segment_kernel, src.dtype), dim=s,
                   inputs={"grad_rot": kernel_arg(grad_R), "grad_trans": kernel_arg(grad_t), "wsum": sums["wsum"],
                           "src_sum": sums["src_sum"], **_svd_args(svd_u, svd_s, svd_v, valid)},
                   outputs=seg_grads, device=wd)
            if len(src):
                launch(typed_kernel(rigid.rigid_backward_point_kernel, src.dtype), dim=len(src),
                       inputs={**_point_args(src, dst, weights, segment_ids), **sums, **seg_grads},
                       outputs={"grad_src": kernel_arg(grad_src), "grad_dst": kernel_arg(grad_dst),
                                "grad_weights": kernel_arg(grad_w)}, device=wd)
        return grad_src, grad_dst, grad_w, None, None


def fit_rigid(src, dst, segment_ids, num_segments: int, weights=None):
    """Weighted rigid fit (Kabsch / Umeyama, no scale) for every segment in one launch.

    Args:
        src, dst: corresponding points (N, 3) [m]; the fit maps src onto dst.
        segment_ids: (N,) int64 in [0, num_segments), e.g. the object of each point.
        num_segments: S >= 1.
        weights: optional (N,) >= 0 (e.g. soft object membership); 1 by default.

    Returns:
        R: (S, 3, 3) rotations (det +1) and t: (S, 3) with dst ~ R src + t.
        Segments with < 3 points of positive weight or a degenerate (collinear)
        spread get R = I and t = centroid difference (t = 0 without weight).
        Differentiable in src, dst and weights (hand-written polar-factor gradient).
    """
    src = check_tensor("src", src, (None, 3), dtypes=FLOATS)
    n = len(src)
    dst = check_tensor("dst", dst, (n, 3), dtypes=(src.dtype,), device=src.device)
    segment_ids = check_tensor("segment_ids", segment_ids, (n,), dtypes=(torch.int64,), device=src.device)
    num_segments = check_int("num_segments", num_segments)
    span = checked_range(segment_ids)
    if span and (span[0] < 0 or span[1] >= num_segments):
        raise ValueError(f"segment_ids: values must lie in [0, num_segments={num_segments})")
    if weights is None:
        weights = torch.ones(n, dtype=src.dtype, device=src.device)
    weights = check_tensor("weights", weights, (n,), dtypes=(src.dtype,), device=src.device)
    span = checked_range(weights)
    if span and span[0] < 0:
        raise ValueError("weights: must be >= 0")
    return _FitRigid.apply(src.contiguous(), dst.contiguous(), weights.contiguous(), segment_ids.contiguous(),
                           num_segments)
