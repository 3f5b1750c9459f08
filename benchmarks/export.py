"""USD export benchmark: writing and reading back a rollout of T frames x N Gaussians.

The rollout is 10 rigid objects spinning and drifting (random Gaussians, SH degree 3),
with the 4-camera table rig. Prints write / read time and file size per format.

    python benchmarks/export.py --frames 300 --gaussians 100000
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import torch

import warpgs as wg
from warpgs.model.rotations import quat_multiply


def spinning_objects(frames: int, n: int, seed: int = 0) -> wg.Rollout:
    gen = torch.Generator().manual_seed(seed)
    ids = torch.arange(10).repeat_interleave(n // 10 + 1)[:n]
    x0 = 0.05 * torch.randn(n, 3, generator=gen) + torch.linspace(-0.5, 0.5, 10)[ids, None]
    g = wg.Gaussians(x0, torch.nn.functional.normalize(torch.randn(n, 4, generator=gen), dim=1),
                     torch.full((n, 3), -5.0), torch.zeros(n), 0.1 * torch.randn(n, 16, 3, generator=gen),
                     object_ids=ids)
    angle = torch.arange(frames, dtype=torch.float32)[:, None] * 0.05 * (1 + ids)[None]  # (T, N)
    c, s = torch.cos(angle), torch.sin(angle)
    positions = torch.stack([c * x0[:, 0] - s * x0[:, 1], s * x0[:, 0] + c * x0[:, 1], x0[:, 2].expand(frames, -1)], -1)
    half = angle / 2
    spin = torch.stack([torch.cos(half), torch.zeros_like(half), torch.zeros_like(half), torch.sin(half)], -1)
    quats = quat_multiply(spin, g.quats.expand(frames, -1, -1))
    return wg.Rollout(g, positions, quats, wg.Cameras.from_rig("table4", width=640, height=480), "spinning")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--gaussians", type=int, default=100_000)
    p.add_argument("--formats", nargs="+", default=[".usdc", ".usda"])
    a = p.parse_args()
    rollout = spinning_objects(a.frames, a.gaussians)
    print(f"rollout: {a.frames} frames x {a.gaussians} Gaussians\n")
    print("| format | write [s] | read back [s] | file [MiB] |")
    print("|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for suffix in a.formats:
            path = Path(tmp) / f"rollout{suffix}"
            start = time.perf_counter()
            wg.export_usd(rollout, path)
            written = time.perf_counter() - start
            start = time.perf_counter()
            back, = wg.read_usd(path)
            read = time.perf_counter() - start
            if not math.isclose(float((back.positions - rollout.positions).abs().max()), 0.0, abs_tol=1e-6):
                raise SystemExit(f"{suffix}: positions read back differ")
            print(f"| {suffix} | {written:.2f} | {read:.2f} | {path.stat().st_size / 2**20:.0f} |")


if __name__ == "__main__":
    main()
