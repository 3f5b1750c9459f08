"""Argument checks shared by every public entry point: clear errors that name the argument."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

import numpy as np
import torch

__all__ = ["as_tensor", "check_int", "check_tensor", "check_offsets", "check_quats", "check_object_count",
           "trusted_values", "values_trusted", "value_range", "checked_range", "MAX_OBJECTS", "MIN_QUAT_NORM"]

MAX_OBJECTS = 4096  # hard object ids per scene (0 .. MAX_OBJECTS-1): each id is a column of an (N, M) membership
MIN_QUAT_NORM = 1e-12  # a rotation quaternion's smallest norm: below it, normalising gives NaN or noise

_state = threading.local()


@contextlib.contextmanager
def trusted_values() -> Iterator[None]:
    """Skip the checks that read tensor values (NaN / Inf scans, index ranges, offsets) inside.

    Each such check copies a result to the host, which waits for the device. The dynamics
    model validates its own inputs once and runs its internal ops (on tensors it built)
    inside this. Shapes, dtypes and devices are still checked.
    """
    previous = values_trusted()
    _state.trusted = True
    try:
        yield
    finally:
        _state.trusted = previous


def values_trusted() -> bool:
    """True inside :func:`trusted_values` (on this thread)."""
    return getattr(_state, "trusted", False)


def value_range(t: torch.Tensor) -> tuple:
    """(min, max) of a non-empty tensor as Python numbers, in one host read."""
    return tuple(torch.stack(torch.aminmax(t.detach())).tolist())


def checked_range(t: torch.Tensor) -> tuple | None:
    """:func:`value_range` for a value check; None (nothing to check) for an empty tensor or
    inside :func:`trusted_values`."""
    return None if t.numel() == 0 or values_trusted() else value_range(t)


def as_tensor(name: str, value) -> torch.Tensor:
    """``value`` as a torch tensor (numpy arrays are wrapped without a copy)."""
    if isinstance(value, torch.Tensor):
        return value
    if isinstance(value, np.ndarray):
        if value.dtype == object:
            raise TypeError(f"{name}: object arrays are not accepted")
        return torch.from_numpy(np.ascontiguousarray(value))
    raise TypeError(f"{name}: expected a torch.Tensor or numpy.ndarray, got {type(value).__name__}")


def check_int(name: str, value, low: int | None = 1, high: int | None = None, *, allow_none: bool = False,
              why: str = "") -> int | None:
    """``value`` as a Python int in ``low..high`` (a None bound: open on that side); None passes where
    ``allow_none``. bool is refused (``True`` is an int to Python, never a count); numpy integers pass.

    TypeError for a value that is no int, ValueError for one out of range; either says
    ``{name}: expected {what} ({why}), got {value!r}``.
    """
    if value is None and allow_none:
        return None
    if high is None:
        want = "an int" if low is None else f"an int >= {low}"
    else:
        want = f"an int <= {high}" if low is None else f"an int in {low}..{high}"
    want = ("None or " if allow_none else "") + want + (f" ({why})" if why else "")
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name}: expected {want}, got {value!r} ({type(value).__name__})")
    if (low is not None and value < low) or (high is not None and value > high):
        raise ValueError(f"{name}: expected {want}, got {value!r}")
    return int(value)


def check_tensor(name: str, value, shape: tuple, dtypes: tuple = (torch.float32, torch.float64),
                 device: torch.device | None = None, finite: bool = True) -> torch.Tensor:
    """Check ``value`` is a tensor of ``shape`` (``None`` entries match any size) and one of ``dtypes``."""
    t = as_tensor(name, value)
    if t.dtype not in dtypes:
        raise TypeError(f"{name}: expected dtype {' or '.join(str(d) for d in dtypes)}, got {t.dtype}")
    if t.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {tuple(t.shape)}")
    if device is not None and t.device != torch.device(device):
        raise ValueError(f"{name}: on device {t.device}, expected {device}")
    if finite and t.is_floating_point() and not values_trusted() and not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: contains NaN or Inf")
    return t


def check_offsets(name: str, offsets, n: int, device=None) -> torch.Tensor:
    """Packed-scene boundaries: (B+1,) int64, B >= 1, starting at 0, ending at ``n``, never decreasing."""
    off = as_tensor(name, offsets)
    if off.dtype != torch.int64 or off.ndim != 1 or off.shape[0] < 2:
        raise ValueError(f"{name}: expected int64 of shape (B+1,) with B >= 1, got {off.dtype} {tuple(off.shape)}")
    if device is not None and off.device != torch.device(device):
        raise ValueError(f"{name}: on device {off.device}, expected {device}")
    if values_trusted():
        return off
    off_cpu = off.cpu()
    if int(off_cpu[0]) != 0 or int(off_cpu[-1]) != n or bool((off_cpu[1:] < off_cpu[:-1]).any()):
        raise ValueError(f"{name}: must start at 0, end at N={n} and never decrease, got {off_cpu.tolist()}")
    return off


def check_quats(name: str, quats: torch.Tensor) -> None:
    """Refuse rotation quaternions (N, 4) of norm below ``MIN_QUAT_NORM`` (a zero quaternion is no
    rotation; normalising it gives NaN). Skipped inside :func:`trusted_values`."""
    if values_trusted() or quats.numel() == 0:
        return
    small = quats.detach().norm(dim=-1) < MIN_QUAT_NORM
    if bool(small.any()):
        rows = small.nonzero()[:, 0]
        raise ValueError(f"{name}: {len(rows)} rotation(s) of norm < MIN_QUAT_NORM = {MIN_QUAT_NORM} (a zero "
                         f"quaternion is no rotation), first at row {int(rows[0])}")


def check_object_count(name: str, largest_id: int) -> None:
    """Refuse a hard object id that would make the (N, M) membership wider than ``MAX_OBJECTS``."""
    if largest_id >= MAX_OBJECTS:
        raise ValueError(f"{name}: id {largest_id} is over the limit of MAX_OBJECTS = {MAX_OBJECTS} objects (ids "
                         f"0..{MAX_OBJECTS - 1}); hard ids index the objects of a scene, number them from 0")
