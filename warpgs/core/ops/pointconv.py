"""The fused masked PointConv sum (paper eq. 11), :func:`masked_pointconv_aggregate`, over the Warp
kernels in ``warpgs.kernels.pointconv``: forward and backward hand-written, the (N, K, Cin) gather
never materialised, in the kernels' GPU layout on CUDA and their CPU layout on the CPU. Its torch
twin: ``warpgs.kernels.reference.masked_pointconv_aggregate``.
"""

from __future__ import annotations

import torch

from ...kernels import collectives, pointconv
from ...kernels.launch import launch
from ...utils.bridge import kernel_arg, torch_stream, typed_kernel
from ...utils.checks import check_tensor, checked_range
from ._common import FLOATS

__all__ = ["LAYOUTS", "default_layout", "masked_pointconv_aggregate"]

# The kernels' two thread layouts (``warpgs.kernels.pointconv``): "channels", a thread per (row,
# channel), for CUDA; "rows", a thread per row, for Warp's one-thread CPU backend.
LAYOUTS = ("channels", "rows")


def default_layout(device: torch.device) -> str:
    """The layout ``masked_pointconv_aggregate`` picks on ``device`` when given none."""
    return "channels" if device.type == "cuda" else "rows"


class _MaskedAggregate(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, w, idx, m, eps, layout):
        n, k, cmid = w.shape
        out = torch.empty(n, x.shape[1] * cmid, dtype=x.dtype, device=x.device)
        denom = torch.empty(n, dtype=x.dtype, device=x.device)
        if n:
            rows = layout == "rows"
            kernel = pointconv.aggregate_forward_rows_kernel if rows else pointconv.aggregate_forward_kernel
            with torch_stream(x.device) as wd:
                launch(typed_kernel(kernel, x.dtype), dim=n if rows else (n, x.shape[1]),
                       inputs={"x": kernel_arg(x), "w": kernel_arg(w), "idx": kernel_arg(idx), "m": kernel_arg(m),
                               "eps": eps},
                       outputs={"out": kernel_arg(out), "denom": kernel_arg(denom)}, device=wd)
        ctx.save_for_backward(x, w, idx, m, out, denom)
        ctx.eps = eps
        ctx.layout = layout
        return out

    @staticmethod
    def backward(ctx, grad_out):
        x, w, idx, m, out, denom = ctx.saved_tensors
        grad_out = grad_out.contiguous()
        n, k, cmid = w.shape
        grad_x = torch.zeros_like(x)
        grad_w = torch.empty_like(w)
        grad_m = torch.empty_like(m)
        if n:
            # Row dot products by bmm: (grad_out * out).sum(1) would allocate another (N, Cin*Cmid).
            grad_dot_out = torch.bmm(grad_out.unsqueeze(1), out.unsqueeze(2)).view(n)
            neighbour_args = {"w": kernel_arg(w), "idx": kernel_arg(idx), "m": kernel_arg(m),
                              "denom": kernel_arg(denom)}
            with torch_stream(x.device) as wd:
                if ctx.layout == "rows":
                    launch(typed_kernel(pointconv.aggregate_backward_rows_kernel, x.dtype), dim=n,
                           inputs={"grad_out": kernel_arg(grad_out), "grad_dot_out": kernel_arg(grad_dot_out),
                                   "x": kernel_arg(x), **neighbour_args, "eps": ctx.eps},
                           outputs={"grad_x": kernel_arg(grad_x), "grad_w": kernel_arg(grad_w),
                                    "grad_m": kernel_arg(grad_m)}, device=wd)
                else:
                    launch(typed_kernel(pointconv.aggregate_backward_x_kernel, x.dtype), dim=(n, x.shape[1]),
                           inputs={"grad_out": kernel_arg(grad_out), **neighbour_args},
                           outputs={"grad_x": kernel_arg(grad_x)}, device=wd)
                    # CUDA: one lane per four j of a neighbour (they must fit a warp's aligned lanes).
                    quads = cmid // 4
                    lanes = quads if (wd.is_cuda and cmid % 4 == 0 and quads <= collectives.WARP_LANES
                                      and quads & (quads - 1) == 0) else 1
                    launch(typed_kernel(pointconv.aggregate_backward_wm_kernel, x.dtype), dim=(n, k, lanes),
                           inputs={"grad_out": kernel_arg(grad_out), "grad_dot_out": kernel_arg(grad_dot_out),
                                   "x": kernel_arg(x), **neighbour_args, "eps": ctx.eps, "lanes": lanes},
                           outputs={"grad_w": kernel_arg(grad_w), "grad_m": kernel_arg(grad_m)}, device=wd)
        return grad_x, grad_w, None, grad_m, None, None


def masked_pointconv_aggregate(x, w, idx, m, eps: float = 1e-6, *, layout: str | None = None) -> torch.Tensor:
    """Masked, normalised PointConv neighbourhood sum (paper eq. 11), fused.

    ``out[n, c*Cmid + j] = sum_k m[n,k] x[idx[n,k], c] w[n,k,j] / max(sum_k m[n,k], eps)``

    Args:
        x: input features (P, Cin) of the source points.
        w: kernel-MLP weights (N, K, Cmid) for each query's neighbours.
        idx: (N, K) int64 indices into ``x``, -1 for padding (ignored).
        m: (N, K) masks, ``w_i . w_0`` (object conv) or ``1 - w_i . w_0`` (relational conv).
        eps: floor of the normaliser, so an all-zero mask row gives zeros.
        layout: the kernels' thread layout, one of ``LAYOUTS``; None: ``default_layout(x.device)``,
            "channels" on CUDA (laid out for coalesced reads) and "rows" on the CPU (1.4-1.9x faster
            there than "channels"; not measured on CUDA). Both give the same sums.

    Returns:
        (N, Cin * Cmid), differentiable in x, w and m. Never materialises (N, K, Cin).
    """
    x = check_tensor("x", x, (None, None), dtypes=FLOATS)
    w = check_tensor("w", w, (None, None, None), dtypes=(x.dtype,), device=x.device)
    n, k, cmid = w.shape
    idx = check_tensor("idx", idx, (n, k), dtypes=(torch.int64,), device=x.device)
    m = check_tensor("m", m, (n, k), dtypes=(x.dtype,), device=x.device)
    span = checked_range(idx)
    if span and (span[0] < -1 or span[1] >= len(x)):
        raise ValueError(f"idx: values must be -1 (padding) or lie in [0, {len(x)}) (rows of x), "
                         f"got {span[0]}..{span[1]}")
    if not (isinstance(eps, float) and eps > 0):
        raise ValueError(f"eps: expected a float > 0, got {eps!r}")
    if layout is None:
        layout = default_layout(x.device)
    elif layout not in LAYOUTS:
        raise ValueError(f"layout: expected one of {LAYOUTS} or None, got {layout!r}")
    return _MaskedAggregate.apply(x.contiguous(), w.contiguous(), idx.contiguous(), m.contiguous(), eps, layout)
