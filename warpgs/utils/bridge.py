"""The Warp <-> PyTorch bridge every kernel wrapper uses.

- :func:`warp_device` maps a torch device to the Warp device of the same memory.
- :func:`to_warp` wraps a torch tensor as a ``wp.array`` without copying,
  after checking it is contiguous and of the expected dtype; :func:`kernel_arg`
  wraps it as the bare array descriptor a ``wp.launch`` argument needs (a
  quarter of the cost: a step passes ~200 of them), with its strides.
- :func:`torch_stream` makes Warp launch on the CUDA stream torch is using,
  so neither side reads memory the other has not finished writing.
- :func:`wxyz_to_xyzw` / :func:`xyzw_to_wxyz`: warpgs stores quaternions
  w, x, y, z (3DGS, gsplat, the paper's files); ``wp.quat`` is x, y, z, w.
  Convert only where a tensor becomes a ``wp.quat`` array and back.
"""

from __future__ import annotations

import contextlib
import functools
from typing import Any, Iterator

import numpy as np
import torch
import warp as wp

# No start-up banner or per-module compile messages from a library;
# set wp.config.log_level = wp.LOG_INFO to see them.
if wp.config.log_level < wp.LOG_WARNING:
    wp.config.log_level = wp.LOG_WARNING

__all__ = ["active_tape", "init_warp", "paused_tape", "torch_on_warp_stream", "warp_device", "to_warp", "kernel_arg",
           "typed_kernel", "torch_stream", "wxyz_to_xyzw", "xyzw_to_wxyz"]


@functools.cache
def init_warp() -> None:
    """Initialise Warp once."""
    wp.init()


def warp_device(device: torch.device | str) -> wp.context.Device:
    """The Warp device for a torch device (``cpu`` or ``cuda:i``)."""
    init_warp()
    device = torch.device(device)
    if device.type == "cpu":
        return wp.get_device("cpu")
    if device.type == "cuda":
        index = torch.cuda.current_device() if device.index is None else device.index
        if not wp.is_cuda_available():
            raise ValueError(f"device: torch tensor is on {device}, but Warp finds no CUDA device")
        return wp.get_device(f"cuda:{index}")
    raise ValueError(f"device: {device} is not supported by Warp (expected cpu or cuda)")


def to_warp(t: torch.Tensor, dtype=None, name: str = "tensor", requires_grad: bool = False) -> wp.array:
    """Wrap ``t`` as a ``wp.array`` sharing its memory.

    ``dtype`` is a Warp dtype (e.g. ``wp.vec3``, ``wp.float32``); vector types
    consume the trailing dimension. ``t`` must be contiguous so Warp's strides
    are torch's strides.
    """
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if not t.is_contiguous():
        raise ValueError(f"{name}: expected a contiguous tensor (call .contiguous())")
    warp_device(t.device)
    return wp.from_torch(t, dtype=dtype, requires_grad=requires_grad)


@functools.cache
def typed_kernel(kernel: wp.Kernel, dtype: torch.dtype) -> wp.Kernel:
    """The overload of a generic kernel whose ``Any`` arrays and scalars are ``dtype``.

    Generic kernels infer their types from ``wp.array`` arguments; :func:`kernel_arg`
    descriptors carry none, so they launch this overload instead (the same one the
    inference would pick: no extra compile).
    """
    wdtype = wp.dtype_from_torch(dtype)
    arg_types = []
    for arg in kernel.adj.args:
        t = arg.type
        if wp.types.is_array(t) and t.dtype is Any:
            t = type(t)(dtype=wdtype, ndim=t.ndim)
        elif t is Any:
            t = wdtype
        arg_types.append(t)
    return wp.overload(kernel, arg_types)


def kernel_arg(t: torch.Tensor, dtype=None):
    """``t`` as a ``wp.launch`` argument sharing its memory: the array descriptor alone, holding
    a reference to ``t`` so the memory outlives the launch. Any strides Warp can index are kept
    (a broadcast gradient has stride 0); a vector or matrix ``dtype`` needs contiguous trailing
    components. For Warp APIs that take a ``wp.array`` (``wp.utils.radix_sort_pairs``), use
    :func:`to_warp`."""
    try:
        arg = wp.from_torch(t, dtype=dtype, requires_grad=False, return_ctype=True)
    except RuntimeError as e:
        raise ValueError(f"tensor: {e}") from None
    arg.owner = t
    return arg


@contextlib.contextmanager
def torch_stream(device: torch.device | str) -> Iterator[wp.context.Device]:
    """Run the Warp launches inside on torch's current stream of ``device``; yields the Warp device.

    A user's active ``wp.Tape`` is paused meanwhile: warpgs's kernels reach the tape through
    their hand-written adjoints (:mod:`warpgs.core.arrays`), never as raw launches the tape would
    try to differentiate itself.
    """
    wd = warp_device(device)
    with paused_tape():
        if wd.is_cuda:
            with wp.ScopedDevice(wd), wp.ScopedStream(_warp_stream(torch.cuda.current_stream(torch.device(device)))):
                yield wd
        else:
            with wp.ScopedDevice(wd):
                yield wd


_WARP_STREAMS: dict = {}  # (device index, CUDA stream handle) -> wp.Stream
_WARP_STREAMS_KEPT = 16


def _warp_stream(stream: torch.cuda.Stream) -> wp.Stream:
    """The ``wp.Stream`` of a torch stream, made once: each new wrapper registers the stream with
    Warp's runtime (and unregisters it when collected), and a render enters two scopes. A kept
    wrapper holds its torch stream, so the handle cannot be reused by another stream meanwhile;
    the oldest are dropped past 16."""
    key = (stream.device_index, stream.cuda_stream)
    ws = _WARP_STREAMS.get(key)
    if ws is None:
        if len(_WARP_STREAMS) >= _WARP_STREAMS_KEPT:
            del _WARP_STREAMS[next(iter(_WARP_STREAMS))]
        ws = _WARP_STREAMS[key] = wp.stream_from_torch(stream)
    return ws


def torch_on_warp_stream(device: wp.context.Device):
    """Context that makes torch run on Warp's current stream of ``device`` (a no-op on the CPU)."""
    if device.is_cuda:
        return torch.cuda.stream(wp.stream_to_torch(wp.get_stream(device)))
    return contextlib.nullcontext()


def active_tape() -> wp.Tape | None:
    """The ``wp.Tape`` being recorded, if any. Warp 1.19 keeps it on its runtime and has no public getter."""
    return wp._src.context.runtime.tape


@contextlib.contextmanager
def paused_tape() -> Iterator[wp.Tape | None]:
    """Stop recording onto the active tape inside (yields that tape)."""
    runtime = wp._src.context.runtime
    tape, runtime.tape = runtime.tape, None
    try:
        yield tape
    finally:
        runtime.tape = tape


def _roll_last(q, shift: int):
    # A roll, not q[..., [1, 2, 3, 0]]: a list index is a host tensor copied to the device,
    # which a CUDA graph capture refuses.
    return np.roll(q, shift, axis=-1) if isinstance(q, np.ndarray) else torch.roll(q, shift, -1)


def wxyz_to_xyzw(q):
    """Quaternions w, x, y, z -> x, y, z, w (torch tensor or numpy array, last axis)."""
    _check_quat(q)
    return _roll_last(q, -1)


def xyzw_to_wxyz(q):
    """Quaternions x, y, z, w -> w, x, y, z (torch tensor or numpy array, last axis)."""
    _check_quat(q)
    return _roll_last(q, 1)


def _check_quat(q) -> None:
    if not isinstance(q, (torch.Tensor, np.ndarray)):
        raise TypeError(f"q: expected a torch.Tensor or numpy.ndarray, got {type(q).__name__}")
    if q.ndim < 1 or q.shape[-1] != 4:
        raise ValueError(f"q: expected quaternions with a last axis of 4, got shape {tuple(q.shape)}")
