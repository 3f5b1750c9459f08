"""warpgs.step benchmark: one learned dynamics step vs the number of Gaussians.

The scene is a collapsing tower of 10 cubes (8 cm) whose surfaces carry the
Gaussians, so every level of the U-Net has contacts. Prints median time and
peak memory (see common.py) per size.

    python benchmarks/step.py --device cuda --sizes 10000 100000 1000000
"""

from __future__ import annotations

import argparse

import torch
from common import kernel_table, median_time, peak_memory

import warpgs as wg


def tower(n: int, device: str, seed: int = 0):
    """n surface points on 10 stacked 8 cm cubes, each falling and sliding a little."""
    gen = torch.Generator().manual_seed(seed)
    ids = torch.arange(10).repeat_interleave(n // 10 + 1)[:n]
    centres = torch.stack([0.01 * torch.randn(10, generator=gen), 0.01 * torch.randn(10, generator=gen),
                           0.04 + 0.08 * torch.arange(10.0)], 1)
    p = torch.rand(n, 3, generator=gen) - 0.5
    face = torch.randint(0, 3, (n,), generator=gen)
    p[torch.arange(n), face] = torch.sign(p[torch.arange(n), face]) * 0.5  # project onto a face
    x = centres[ids] + 0.08 * p
    v = torch.tensor([0.003, 0.0, -0.005]) * torch.rand(10, 1, generator=gen)
    positions = torch.stack([x - 2 * v[ids], x - v[ids], x])
    quats = torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1)
    return wg.State.from_torch(positions.to(device), quats.to(device), ids.to(device))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--profile", type=int, nargs="+", default=[], metavar="N",
                        help="also print where the device time of one step of N Gaussians goes")
    args = parser.parse_args()
    torch.manual_seed(0)
    model = wg.DynamicsModel().eval().to(args.device)
    name = torch.cuda.get_device_name() if args.device.startswith("cuda") else "CPU (Warp runs one thread)"
    print(f"# warpgs.step on {args.device}: {name}, default ModelConfig (k=16, pose fitting)\n")
    print("| N Gaussians | time per step [ms] | peak memory [MiB] | Gaussians per second |")
    print("|---|---|---|---|")
    for n in args.sizes:
        state = tower(n, args.device)
        out = state.zeros_like()
        run = lambda: wg.step(model, state, out)  # noqa: E731
        t = median_time(run, args.device, args.repeats)
        mem = peak_memory(run, args.device)
        print(f"| {n:,} | {t * 1e3:.2f} | {mem:.1f} | {n / t:,.0f} |", flush=True)
    for n in args.profile:
        state = tower(n, args.device)
        out = state.zeros_like()
        print(f"\n# one step of {n:,} Gaussians\n")
        print(kernel_table(lambda: wg.step(model, state, out), args.device), flush=True)


if __name__ == "__main__":
    main()
