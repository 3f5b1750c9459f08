"""Warp-level collectives (kernels/collectives.py): per-warp results on CUDA, identity on CPU."""

import pytest
import torch
import warp as wp
from conftest import DEVICES

from warpgs.kernels.collectives import group_min, group_sum, order_key, warp_any, warp_leader, warp_max, warp_sum
from warpgs.utils.bridge import to_warp, torch_stream


@wp.kernel(enable_backward=False)
def _collectives_kernel(x32: wp.array(dtype=wp.float32), x64: wp.array(dtype=wp.float64), xi: wp.array(dtype=int),
                        s32: wp.array(dtype=wp.float32), s64: wp.array(dtype=wp.float64), mx: wp.array(dtype=int),
                        anyv: wp.array(dtype=int), lead: wp.array(dtype=int)):
    t = wp.tid()
    s32[t] = warp_sum(x32[t])
    s64[t] = warp_sum(x64[t])
    mx[t] = warp_max(xi[t])
    anyv[t] = warp_any(wp.where(xi[t] == 77, 1, 0))
    lead[t] = warp_leader()


@pytest.mark.parametrize("device", DEVICES)
def test_collectives_reduce_over_each_warp_of_32_lanes(device):
    n = 128
    gen = torch.Generator().manual_seed(0)
    x64 = torch.randn(n, generator=gen, dtype=torch.float64)
    xi = torch.randint(-50, 50, (n,), generator=gen, dtype=torch.int32)
    xi[40] = 77  # only the second warp holds the value warp_any looks for
    ins = [x64.float().to(device), x64.to(device), xi.to(device)]
    outs = [torch.empty(n, device=device), torch.empty(n, dtype=torch.float64, device=device)] + [
        torch.empty(n, dtype=torch.int32, device=device) for _ in range(3)]
    with torch_stream(device) as wd:
        wp.launch(_collectives_kernel, dim=n, inputs=[to_warp(t) for t in ins], outputs=[to_warp(t) for t in outs],
                  device=wd)
    s32, s64, mx, anyv, lead = [t.cpu() for t in outs]
    lanes = 32 if device == "cuda" else 1  # on CPU each thread is its own warp
    warps = torch.arange(n) // lanes
    assert torch.allclose(s64, torch.zeros(n, dtype=torch.float64).index_add(0, warps, x64)[warps], atol=1e-12)
    assert torch.allclose(s32.double(), s64, atol=1e-4)
    assert torch.equal(mx, xi.reshape(-1, lanes).amax(1)[warps])
    assert torch.equal(anyv.bool(), (warps == warps[40]) if lanes == 32 else (xi == 77))
    assert torch.equal(lead.bool(), torch.arange(n) % lanes == 0)


@wp.kernel(enable_backward=False)
def _group_kernel(x: wp.array(dtype=wp.float64), xi: wp.array(dtype=int), d: wp.array(dtype=wp.float32),
                  width: int, out: wp.array(dtype=wp.float64), out_i: wp.array(dtype=int),
                  out_min: wp.array(dtype=wp.uint64), keys: wp.array(dtype=wp.uint64)):
    t = wp.tid()
    out[t] = group_sum(x[t], width)
    out_i[t] = group_sum(xi[t], width)
    keys[t] = order_key(d[t], t)
    out_min[t] = group_min(keys[t], width)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("width", [1, 2, 4, 32])
def test_group_collectives_reduce_over_aligned_lane_groups(device, width):
    n = 100  # not a multiple of 32: the last warp is partial, its groups are whole (n % width == 0)
    n -= n % width
    gen = torch.Generator().manual_seed(width)
    x = torch.randn(n, generator=gen, dtype=torch.float64)
    xi = torch.randint(-9, 9, (n,), generator=gen, dtype=torch.int32)
    d = torch.rand(n, generator=gen).float()
    d[5] = d[4]  # a tie: the key orders it by index
    out, out_i = torch.empty(n, dtype=torch.float64, device=device), torch.empty(n, dtype=torch.int32, device=device)
    out_min, keys = (torch.empty(n, dtype=torch.int64, device=device) for _ in range(2))
    with torch_stream(device) as wd:
        wp.launch(_group_kernel, dim=n, inputs=[to_warp(x.to(device)), to_warp(xi.to(device)), to_warp(d.to(device)),
                                                width],
                  outputs=[to_warp(out), to_warp(out_i), to_warp(out_min, wp.uint64), to_warp(keys, wp.uint64)],
                  device=wd)
    groups = torch.arange(n) // (width if device == "cuda" else 1)  # CPU: each thread its own group
    assert torch.allclose(out.cpu(), torch.zeros(n, dtype=torch.float64).index_add(0, groups, x)[groups], atol=1e-12)
    assert torch.equal(out_i.cpu(), torch.zeros(n, dtype=torch.int32).index_add(0, groups, xi)[groups])
    # Keys order by distance, then index; the group minimum is the key of the group's nearest.
    order = sorted(range(n), key=lambda i: (float(d[i]), i))
    assert [int(v) for v in keys.cpu().view(-1).argsort()] == order
    g = groups.tolist()
    nearest = {}
    for i in order:
        nearest.setdefault(g[i], i)
    assert torch.equal(out_min.cpu(), keys.cpu()[[nearest[gi] for gi in g]])
