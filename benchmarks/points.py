"""Point-kernel benchmark: warpgs knn / masked aggregate beside the patterns other codebases use.

Prints one markdown table of median time and peak memory:
- knn, k=16: ``warpgs.ops.knn`` (Warp kernels over a cell-sorted grid) vs a KD-tree (scipy cKDTree, CPU)
  and chunked ``torch.cdist`` + ``topk``;
- masked aggregate, K=16, Cin=64, Cmid=4: ``warpgs.ops.masked_pointconv_aggregate``
  in the layout the device picks and in the other one (``ops.pointconv.LAYOUTS``), vs gather + einsum
  (forward and forward+backward).

The warpgs rows run the ops as the dynamics model calls them, inside
``warpgs.utils.checks.trusted_values()`` (the model checks its inputs once per step), knn with
its search stages planned once and reused (as the model does); the "with value checks"
rows add the public ops' NaN scans and index-range reads, each a host read that waits for
the device, and knn's stage planning (a density sample and one more read) in every call.

Peak memory (see common.py) is torch's peak allocation on CUDA (the search grid's
buffers are torch tensors, so they count) and the rise of resident memory on CPU.

    python benchmarks/points.py --device cuda --sizes 100000 1000000
"""

from __future__ import annotations

import argparse
import functools

import numpy as np
import torch
from common import kernel_table, median_time, peak_memory

import warpgs as wg
from warpgs.core.ops.pointconv import LAYOUTS, default_layout
from warpgs.kernels import reference as ref
from warpgs.utils.checks import trusted_values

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


def trusted(fn):
    """``fn`` inside ``trusted_values()``: no host reads for value checks, as in the model."""
    def run(*args):
        with trusted_values():
            return fn(*args)
    return run


def planned_knn(radius: float):
    """knn as the model calls it: its search stages planned once (``ops.knn_stages``, one host
    read) and reused, as the model does for ``KNN_REPLAN_STEPS`` steps; the plan is made in the
    untimed warm-up call."""
    plan = {}

    def run(points):
        if "stages" not in plan:
            plan["stages"] = wg.ops.knn_stages(points, K, radius)
        return wg.ops.knn(points, K, radius, stages=plan["stages"])
    return run


def forward_backward(fn):
    def run(x, w, idx, m):
        out = fn(x, w, idx, m)
        out.backward(torch.ones_like(out))
    return run


def cases(n: int, device: str):
    """(operation, implementation, setup -> args, call) for one size."""
    r = knn_radius(n)
    def pts():
        return (make_points(n, device),)
    yield "knn k=16", "warpgs (cell grid, as the model calls it)", pts, trusted(planned_knn(r))
    yield "knn k=16", "warpgs, with value checks and planning", pts, lambda p: wg.ops.knn(p, K, r)
    if device == "cpu":
        yield "knn k=16", "KD-tree (scipy cKDTree)", pts, lambda p: kdtree(p, K, r)
    if device != "cpu" or n <= 100_000:
        yield "knn k=16", "torch.cdist + topk", pts, lambda p: cdist_topk(p, K, r)
    def fwd():
        return aggregate_inputs(n, device, False)
    def both():
        return aggregate_inputs(n, device, True)
    fused = wg.ops.masked_pointconv_aggregate
    # The thread layout the device does not pick by default.
    other = next(layout for layout in LAYOUTS if layout != default_layout(torch.device(device)))
    other_layout = functools.partial(fused, layout=other)
    yield "aggregate fwd", "warpgs (fused Warp kernel)", fwd, trusted(fused)
    yield "aggregate fwd", "warpgs, with value checks", fwd, fused
    yield "aggregate fwd", f"warpgs, {other} layout", fwd, trusted(other_layout)
    yield "aggregate fwd", "gather + einsum", fwd, ref.masked_pointconv_aggregate
    yield "aggregate fwd+bwd", "warpgs (fused Warp kernel)", both, trusted(forward_backward(fused))
    yield "aggregate fwd+bwd", "warpgs, with value checks", both, forward_backward(fused)
    yield "aggregate fwd+bwd", f"warpgs, {other} layout", both, trusted(forward_backward(other_layout))
    yield "aggregate fwd+bwd", "gather + einsum", both, forward_backward(ref.masked_pointconv_aggregate)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--ops", nargs="+", choices=["knn", "aggregate"], default=["knn", "aggregate"])
    parser.add_argument("--skip-cdist-above", type=int, default=None, metavar="N",
                        help="leave out the torch.cdist baseline for sizes above N (it takes ~90 s at 1M)")
    parser.add_argument("--profile", type=int, nargs="+", default=[], metavar="N",
                        help="also print where the device time of knn and aggregate fwd+bwd of N points goes")
    args = parser.parse_args()
    name = torch.cuda.get_device_name() if args.device.startswith("cuda") else "CPU (Warp runs one thread)"
    print(f"# point kernels on {args.device}: {name}\n")
    print("| op | N | implementation | time [ms] | peak memory [MiB] | speed-up vs warpgs |")
    print("|---|---|---|---|---|---|")
    for n in args.sizes:
        base = {}
        for op, impl, setup, call in cases(n, args.device):
            if op.split()[0] not in args.ops:
                continue
            if impl.startswith("torch.cdist") and args.skip_cdist_above is not None and n > args.skip_cdist_above:
                continue
            inputs = setup()
            t = median_time(lambda: call(*inputs), args.device, args.repeats)
            mem = peak_memory(lambda: call(*inputs), args.device)
            del inputs
            base.setdefault(op, t)
            print(f"| {op} | {n:,} | {impl} | {t * 1e3:.2f} | {mem:.1f} | {t / base[op]:.2f}x |", flush=True)
    for n in args.profile:
        for op, impl, setup, call in cases(n, args.device):
            if impl.startswith("warpgs (") and op != "aggregate fwd":
                inputs = setup()
                print(f"\n# {op}, {n:,} points, as the model calls it\n")
                print(kernel_table(lambda: call(*inputs), args.device), flush=True)


if __name__ == "__main__":
    main()
