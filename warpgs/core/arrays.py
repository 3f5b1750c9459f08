"""Warp-array entry points: render, the point ops and rigid fitting on ``wp.array`` s, on a ``wp.Tape``.

For Warp users who keep everything in Warp arrays, e.g. to optimise a simulation's
initial conditions against images through the learned dynamics::

    with wp.Tape() as tape:
        rgb, alpha, depth = wg.arrays.render(means, quats, log_scales, logit_opacities, sh, cameras)
        wp.launch(image_loss, ..., inputs=[rgb, target], outputs=[loss])
    tape.backward(loss)          # means.grad, quats.grad, ... now hold dloss/d...

Each function runs the torch op of the same name (no copies beyond one snapshot
of each input, so later writes to an input cannot corrupt the gradient) and,
while a tape records, puts one backward step on it that runs that op's
hand-written adjoint kernels through torch autograd: the torch and the Warp
paths share one backward. Gradients reach every input array created with
``requires_grad=True`` (and, through :func:`warpgs.step`, the model's torch
parameters' ``.grad``). Outputs are new arrays with ``requires_grad`` where
they depend on one. Quaternions in Warp arrays are ``wp.quat`` (x, y, z, w).
"""

from __future__ import annotations

from typing import Callable, Sequence

import torch
import warp as wp

from ..utils.bridge import active_tape, torch_on_warp_stream, xyzw_to_wxyz
from . import ops
from .cameras import Cameras
from .gaussians import Gaussians
from .raster import render as _render_torch

__all__ = ["tape_call", "render", "knn", "masked_pointconv_aggregate", "fit_rigid"]


def _snapshot(a: wp.array) -> torch.Tensor:
    """A torch leaf holding a copy of ``a``; it requires grad when ``a`` does."""
    t = wp.to_torch(a, requires_grad=False).detach().clone()
    return t.requires_grad_(bool(a.requires_grad) and t.is_floating_point())


def tape_call(fn: Callable, inputs: Sequence, out_dtypes: Sequence | None = None,
              out: Sequence[wp.array] | None = None) -> list[wp.array]:
    """Run torch function ``fn`` on Warp arrays and record its backward on the active tape.

    Args:
        fn: takes ``inputs`` (wp.arrays as torch tensors, anything else as is), returns a tensor
            or a tuple of tensors.
        inputs: arguments of ``fn``.
        out_dtypes: Warp dtype of each result, for new output arrays; or
        out: existing arrays to write the results into (they need ``requires_grad=True``
            for gradients to flow back through them).

    Returns:
        The output arrays.
    """
    arrays = [a for a in inputs if isinstance(a, wp.array)]
    if not arrays:
        raise ValueError("inputs: expected at least one wp.array")
    device = arrays[0].device
    if any(a.device != device for a in arrays):
        raise ValueError(f"inputs: every wp.array must be on {device}, got {sorted({str(a.device) for a in arrays})}")
    tape = active_tape()
    leaves = [_snapshot(a) if isinstance(a, wp.array) else a for a in inputs]
    with torch_on_warp_stream(device), torch.set_grad_enabled(tape is not None):
        results = fn(*leaves)
        results = list(results) if isinstance(results, (tuple, list)) else [results]
        if out is None:
            if out_dtypes is None or len(out_dtypes) != len(results):
                raise ValueError(f"out_dtypes: expected {len(results)} Warp dtypes")
            out = [wp.from_torch(r.detach().clone().contiguous(), dtype=dt, requires_grad=r.requires_grad)
                   for r, dt in zip(results, out_dtypes)]
        else:
            if len(out) != len(results):
                raise ValueError(f"out: expected {len(results)} arrays, got {len(out)}")
            for r, a in zip(results, out):
                wp.to_torch(a, requires_grad=False).copy_(r.detach().reshape(wp.to_torch(a).shape))
    differentiable = [(r, a) for r, a in zip(results, out) if r.requires_grad]
    if tape is not None and differentiable:
        unwired = [i for i, (_, a) in enumerate(differentiable) if a.grad is None]
        if unwired:
            raise ValueError("out: arrays that carry gradients on a wp.Tape need requires_grad=True")
        sources = [(a, t) for a, t in zip(inputs, leaves) if isinstance(a, wp.array) and t.requires_grad]

        def backward() -> None:
            with torch_on_warp_stream(device):
                for _, t in sources:
                    t.grad = None
                torch.autograd.backward([r for r, _ in differentiable],
                                        [wp.to_torch(a.grad).reshape(r.shape) for r, a in differentiable],
                                        retain_graph=True)  # the tape may be replayed after tape.zero()
                for a, t in sources:
                    if t.grad is not None:
                        wp.to_torch(a.grad).add_(t.grad.reshape(wp.to_torch(a.grad).shape))

        tape.record_func(backward, [a for _, a in differentiable] + [a for a, _ in sources])
    return list(out)


def render(means: wp.array, quats: wp.array, log_scales: wp.array, logit_opacities: wp.array, sh: wp.array,
           cameras: Cameras, background=None, sh_degree: int | None = None) -> tuple[wp.array, wp.array, wp.array]:
    """:func:`warpgs.render` on Warp arrays.

    Args:
        means: (N,) wp.vec3 [m]; quats: (N,) wp.quat (x, y, z, w, unnormalised);
        log_scales: (N,) wp.vec3; logit_opacities: (N,) float32; sh: (N, (d+1)^2) wp.vec3.
        cameras: a :class:`warpgs.Cameras` on the arrays' device.

    Returns:
        rgb (C, H, W) wp.vec3, alpha (C, H, W) float32, expected depth (C, H, W) float32.
    """
    def fn(x, q, s, o, c):
        out = _render_torch(Gaussians(x, xyzw_to_wxyz(q), s, o, c), cameras, background, sh_degree)
        return out.rgb, out.alpha, out.depth

    rgb, alpha, depth = tape_call(fn, [means, quats, log_scales, logit_opacities, sh],
                                  out_dtypes=[wp.vec3, wp.float32, wp.float32])
    return rgb, alpha, depth


def knn(points: wp.array, k: int, radius: float) -> tuple[wp.array, wp.array]:
    """:func:`warpgs.ops.knn` on a (N,) wp.vec3 array: idx (N, k) int64 (-1 padded), d2 (N, k) float32."""
    idx, d2 = tape_call(lambda p: ops.knn(p, k, radius), [points], out_dtypes=[wp.int64, wp.float32])
    return idx, d2


def masked_pointconv_aggregate(x: wp.array, w: wp.array, idx: wp.array, m: wp.array, eps: float = 1e-6) -> wp.array:
    """:func:`warpgs.ops.masked_pointconv_aggregate` on Warp arrays: x (N, Cin), w (N, K, Cmid), idx (N, K) int64,
    m (N, K) -> (N, Cin * Cmid)."""
    out, = tape_call(lambda *a: ops.masked_pointconv_aggregate(*a, eps=eps), [x, w, idx, m],
                     out_dtypes=[x.dtype])
    return out


def fit_rigid(src: wp.array, dst: wp.array, segment_ids: wp.array, num_segments: int,
              weights: wp.array | None = None) -> tuple[wp.array, wp.array]:
    """:func:`warpgs.ops.fit_rigid` on (N,) wp.vec3 (or vec3d) arrays: R (S,) wp.mat33 and t (S,) wp.vec3
    (mat33d / vec3d for float64), with dst ~ R src + t."""
    inputs = [src, dst, segment_ids] + ([] if weights is None else [weights])
    mat, vec = (wp.mat33d, wp.vec3d) if src.dtype == wp.vec3d else (wp.mat33, wp.vec3)
    R, t = tape_call(lambda s, d, i, *w: ops.fit_rigid(s, d, i, num_segments, *w), inputs, out_dtypes=[mat, vec])
    return R, t
