"""Point-kernel benchmark: warpgs knn / masked aggregate beside the patterns other codebases use.

Prints one markdown table of median time and peak memory:
- knn, k=16: ``warpgs.ops.knn`` (Warp hash grid) vs a KD-tree (scipy cKDTree, CPU)
  and chunked ``torch.cdist`` + ``topk``;
- masked aggregate, K=16, Cin=64, Cmid=4: ``warpgs.ops.masked_pointconv_aggregate``
  vs gather + einsum (forward and forward+backward).

Peak memory on CUDA is torch's peak allocation during the call (Warp's hash grid
buffers are reported separately); on CPU it is the rise of resident memory, sampled
every millisecond, in a fresh process running the call once.

    python benchmarks/points.py --device cuda --sizes 100000 1000000
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import statistics
import threading
import time

import numpy as np
import torch

import warpgs as wg
from warpgs.kernels import reference as ref

K, CIN, CMID = 16, 64, 4
CDIST_CHUNK = 1024  # query rows per torch.cdist call, bounding its (chunk, N) distance matrix


def knn_radius(n: int) -> float:
    """Radius holding ~32 points on average for n uniform points in the unit cube (so k=16 fills)."""
    return float((32 * 3 / (4 * np.pi * n)) ** (1 / 3))


def make_points(n: int, device: str, seed: int = 0) -> torch.Tensor:
    return torch.rand(n, 3, generator=torch.Generator().manual_seed(seed)).to(device)


def cdist_topk(points: torch.Tensor, k: int, radius: float):
    idx, d2 = [], []
    for start in range(0, len(points), CDIST_CHUNK):
        d = torch.cdist(points[start:start + CDIST_CHUNK], points) ** 2
        v, i = torch.topk(d, k, dim=1, largest=False)
        i[v > radius * radius] = -1
        idx.append(i)
        d2.append(v)
    return torch.cat(idx), torch.cat(d2)


def kdtree(points: torch.Tensor, k: int, radius: float):
    from scipy.spatial import cKDTree

    p = points.cpu().numpy()
    return cKDTree(p).query(p, k=k, distance_upper_bound=radius)


def aggregate_inputs(n: int, device: str, requires_grad: bool):
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(n, CIN, generator=gen).to(device)
    w = torch.randn(n, K, CMID, generator=gen).to(device)
    idx = torch.randint(0, n, (n, K), generator=gen).to(device)
    m = torch.rand(n, K, generator=gen).to(device)
    if requires_grad:
        x.requires_grad_()
        w.requires_grad_()
        m.requires_grad_()
    return x, w, idx, m


def forward_backward(fn):
    def run(x, w, idx, m):
        out = fn(x, w, idx, m)
        out.backward(torch.ones_like(out))
    return run


def cases(n: int, device: str):
    """(operation, implementation, setup -> args, call) for one size."""
    r = knn_radius(n)
    pts = lambda: (make_points(n, device),)
    yield "knn k=16", "warpgs (Warp hash grid)", pts, lambda p: wg.ops.knn(p, K, r)
    if device == "cpu":
        yield "knn k=16", "KD-tree (scipy cKDTree)", pts, lambda p: kdtree(p, K, r)
    if device != "cpu" or n <= 100_000:
        yield "knn k=16", "torch.cdist + topk", pts, lambda p: cdist_topk(p, K, r)
    fwd = lambda: aggregate_inputs(n, device, False)
    both = lambda: aggregate_inputs(n, device, True)
    yield "aggregate fwd", "warpgs (fused Warp kernel)", fwd, wg.ops.masked_pointconv_aggregate
    yield "aggregate fwd", "gather + einsum", fwd, ref.masked_pointconv_aggregate
    yield "aggregate fwd+bwd", "warpgs (fused Warp kernel)", both, forward_backward(wg.ops.masked_pointconv_aggregate)
    yield "aggregate fwd+bwd", "gather + einsum", both, forward_backward(ref.masked_pointconv_aggregate)


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_call(call, args, device: str, repeats: int) -> float:
    call(*args)  # warm-up: Warp compiles or loads the kernel module
    sync(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call(*args)
        sync(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize()


def _cpu_peak_child(n, device, op, impl, queue):
    # A tiny run first loads libraries and kernel modules, so they do not count as the op's memory.
    chosen = [(setup, call) for o, i, setup, call in cases(64, device) if (o, i) == (op, impl)]
    chosen[0][1](*chosen[0][0]())
    setup, call = [(s, c) for o, i, s, c in cases(n, device) if (o, i) == (op, impl)][0]
    args = setup()
    before = _rss()
    peak = [before]
    done = threading.Event()

    def sample():  # resident memory sampled every millisecond while the op runs
        while not done.is_set():
            peak[0] = max(peak[0], _rss())
            time.sleep(1e-3)

    sampler = threading.Thread(target=sample)
    sampler.start()
    call(*args)
    done.set()
    sampler.join()
    queue.put(max(peak[0], _rss()) - before)


def peak_memory(call, setup, device: str, n: int, op: str, impl: str) -> int:
    if device.startswith("cuda"):
        args = setup()
        sync(device)
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        call(*args)
        sync(device)
        return torch.cuda.max_memory_allocated() - base
    ctx = mp.get_context("spawn")  # fork would inherit torch's OpenMP pool and can deadlock
    queue = ctx.Queue()
    proc = ctx.Process(target=_cpu_peak_child, args=(n, device, op, impl, queue))
    proc.start()
    proc.join()
    return queue.get() if not queue.empty() else -1


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    name = torch.cuda.get_device_name() if args.device.startswith("cuda") else "CPU (Warp runs one thread)"
    print(f"# point kernels on {args.device}: {name}\n")
    print("| op | N | implementation | time [ms] | peak memory [MiB] | speed-up vs warpgs |")
    print("|---|---|---|---|---|---|")
    for n in args.sizes:
        base = {}
        for op, impl, setup, call in cases(n, args.device):
            inputs = setup()
            t = time_call(call, inputs, args.device, args.repeats)
            del inputs
            mem = peak_memory(call, setup, args.device, n, op, impl)
            base.setdefault(op, t)
            print(f"| {op} | {n:,} | {impl} | {t * 1e3:.2f} | {mem / 2**20:.1f} | {t / base[op]:.2f}x |", flush=True)
    if args.device.startswith("cuda"):
        print("\nCUDA peak memory excludes Warp's hash-grid buffers (~4 x 4 bytes per point, plus the cell table).")


if __name__ == "__main__":
    main()
