from typing import Any

import numpy as np
import pytest
import torch
import warp as wp
from conftest import DEVICES

from warpgs.utils.bridge import kernel_arg, to_warp, torch_stream, typed_kernel, warp_device, wxyz_to_xyzw, xyzw_to_wxyz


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
    # Strided views keep their strides (a transpose; a broadcast gradient of stride 0).
    out_t = torch.empty(3, 4, dtype=torch.float64, device=device)
    with torch_stream(device) as wd:
        wp.launch(typed_kernel(_scaled, torch.float64), dim=(3, 4), inputs=[kernel_arg(x.t()), 2.0],
                  outputs=[kernel_arg(out_t)], device=wd)
        wp.launch(typed_kernel(_scaled, torch.float64), dim=(4, 3),
                  inputs=[kernel_arg(torch.ones((), dtype=torch.float64, device=device).expand(4, 3)), 3.0],
                  outputs=[kernel_arg(out)], device=wd)
    assert torch.equal(out_t, 2 * x.t()) and torch.equal(out, torch.full_like(out, 3.0))
    with pytest.raises(ValueError, match="contiguous"):  # a vec3's components must be adjacent
        kernel_arg(torch.zeros(4, 6, device=device)[:, ::2], wp.vec3)


def test_device_mapping():
    assert warp_device("cpu").is_cpu
    with pytest.raises(ValueError, match="not supported by Warp"):
        warp_device("meta")


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_torch_stream_follows_torch_and_keeps_one_wrapper_per_stream():
    side = torch.cuda.Stream()
    seen = []
    for stream in (torch.cuda.current_stream(), side, side):
        with torch.cuda.stream(stream), torch_stream("cuda") as wd:
            seen.append(wp.get_stream(wd))
            assert seen[-1].cuda_stream == stream.cuda_stream
    assert seen[1] is seen[2] and seen[0] is not seen[1]
    x = torch.arange(6.0, device="cuda")
    out = torch.empty_like(x)
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side), torch_stream("cuda") as wd:  # a launch on the side stream, read there
        wp.launch(typed_kernel(_scaled, torch.float32), dim=(6, 1), inputs=[kernel_arg(x.view(6, 1)), 2.0],
                  outputs=[kernel_arg(out.view(6, 1))], device=wd)
        result = out.clone()
    side.synchronize()
    assert torch.equal(result, 2 * x)
