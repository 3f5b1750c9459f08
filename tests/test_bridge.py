from typing import Any

import numpy as np
import pytest
import torch
import warp as wp
from conftest import DEVICES

from warpgs.bridge import (kernel_arg, to_warp, torch_stream, typed_kernel, warp_device, wxyz_to_xyzw,
                           xyzw_to_wxyz)


@wp.kernel
def _rotate(q: wp.array(dtype=wp.quat), v: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    out[i] = wp.quat_rotate(q[i], v[i])


@wp.kernel
def _scaled(x: wp.array2d(dtype=Any), s: Any, out: wp.array2d(dtype=Any)):
    i, j = wp.tid()
    out[i, j] = s * x[i, j]


def _rotate_torch(q_wxyz: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    q = q_wxyz / q_wxyz.norm(dim=1, keepdim=True)
    w, xyz = q[:, :1], q[:, 1:]
    t = 2 * torch.linalg.cross(xyz, v)
    return v + w * t + torch.linalg.cross(xyz, t)


def test_quaternion_order_helpers():
    q = torch.tensor([[1.0, 2.0, 3.0, 4.0]])
    assert wxyz_to_xyzw(q).tolist() == [[2.0, 3.0, 4.0, 1.0]]
    assert torch.equal(xyzw_to_wxyz(wxyz_to_xyzw(q)), q)
    assert np.array_equal(wxyz_to_xyzw(np.array([1, 2, 3, 4])), [2, 3, 4, 1])
    with pytest.raises(ValueError, match="last axis of 4"):
        wxyz_to_xyzw(torch.zeros(3))
    with pytest.raises(TypeError):
        xyzw_to_wxyz([1, 2, 3, 4])


@pytest.mark.parametrize("device", DEVICES)
def test_wxyz_tensor_becomes_the_same_rotation_in_warp(device):
    gen = torch.Generator().manual_seed(0)
    q = torch.randn(64, 4, generator=gen)
    q = (q / q.norm(dim=1, keepdim=True)).to(device)
    v = torch.randn(64, 3, generator=gen).to(device)
    out = torch.empty_like(v)
    with torch_stream(device) as wd:
        wp.launch(_rotate, dim=64, inputs=[to_warp(wxyz_to_xyzw(q).contiguous(), wp.quat), to_warp(v, wp.vec3)],
                  outputs=[to_warp(out, wp.vec3)], device=wd)
    torch.cuda.synchronize() if device == "cuda" else None
    assert torch.allclose(out, _rotate_torch(q, v), atol=1e-5)


@pytest.mark.parametrize("device", DEVICES)
def test_to_warp_shares_memory_and_gradients(device):
    t = torch.zeros(5, 3, device=device, requires_grad=True)
    a = to_warp(t, wp.vec3, requires_grad=True)
    assert a.shape == (5,) and a.device == warp_device(device)
    assert a.ptr == t.data_ptr()
    with pytest.raises(ValueError, match="contiguous"):
        to_warp(torch.zeros(4, 6, device=device)[:, ::2], name="x")
    with pytest.raises(TypeError, match="x: expected a torch.Tensor"):
        to_warp(np.zeros(3), name="x")


@pytest.mark.parametrize("device", DEVICES)
def test_kernel_args_keep_their_tensor_alive_and_launch_typed_overloads(device):
    """Descriptors carry no dtype: generic kernels launch through typed_kernel's overload."""
    x = torch.arange(12.0, dtype=torch.float64, device=device).reshape(4, 3)
    out = torch.empty_like(x)
    arg = kernel_arg(x.t().contiguous().t().contiguous())  # a temporary: only the descriptor holds it
    assert arg.owner.data_ptr() == arg.data and tuple(arg.shape[:2]) == (4, 3)
    with torch_stream(device) as wd:
        wp.launch(typed_kernel(_scaled, torch.float64), dim=(4, 3), inputs=[arg, 2.0], outputs=[kernel_arg(out)],
                  device=wd)
    assert torch.equal(out, 2 * x)
    assert typed_kernel(_scaled, torch.float64) is typed_kernel(_scaled, torch.float64)  # cached
    with pytest.raises(ValueError, match="contiguous"):
        kernel_arg(torch.zeros(4, 6, device=device)[:, ::2])


def test_device_mapping():
    assert warp_device("cpu").is_cpu
    with pytest.raises(ValueError, match="not supported by Warp"):
        warp_device("meta")
