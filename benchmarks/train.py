"""One training iteration at the paper preset, and the paper-scale training time it projects.

A batch of B synthetic scenes (towers of 10 cubes carrying N Gaussians each, see
step.py), K autoregressive steps, every step rendered into C views and compared
with target images (loss of warpgs.train.batch_loss), then backward and an Adam
step. The projection is iterations x time: epochs x scenes x samples_per_scene / B.

    python benchmarks/train.py --device cuda            # paper: B=12, K=3, 4 x 640x480, 50k per scene
    python benchmarks/train.py --device cpu --batch 2 --gaussians 3000 --width 160 --height 120
"""

from __future__ import annotations

import argparse

import torch
import warp as wp
from common import kernel_table, median_time, peak_memory
from step import tower

import warpgs as wg
from warpgs.data import Sample
from warpgs.train import PRESETS, TrainConfig, batch_loss
from warpgs.utils.typed_config import build

PAPER_TRAIN_SCENES = 452  # the paper's training videos (bowling + cube stacks)


def synthetic_sample(n: int, future: int, cams: wg.Cameras, device: str, seed: int) -> Sample:
    x = wp.to_torch(tower(n, "cpu", seed).positions).clone()  # (3, N, 3)
    v = x[2] - x[1]
    positions = torch.cat([x, torch.stack([x[2] + (k + 1) * v for k in range(future)])])
    quats = torch.tensor([[1.0, 0, 0, 0]]).repeat(3 + future, n, 1)
    ids = torch.arange(10).repeat_interleave(n // 10 + 1)[:n]
    gen = torch.Generator().manual_seed(seed)
    g = wg.Gaussians(positions[2], quats[2], torch.full((n, 3), -5.5), torch.full((n,), 2.0),
                     0.5 * torch.randn(n, 1, 3, generator=gen), object_ids=ids)
    images = torch.randint(0, 256, (future, len(cams), cams.height, cams.width, 3), generator=gen, dtype=torch.uint8)
    labels = torch.zeros(future, len(cams), cams.height, cams.width, dtype=torch.int64)
    return Sample("synthetic", 0, g.to(device), positions.to(device), quats.to(device), images.to(device),
                  labels.to(device), cams.to(device))


def main() -> None:
    paper = PRESETS["paper"]
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--batch", type=int, default=paper["batch_size"])
    p.add_argument("--future", type=int, default=3)
    p.add_argument("--gaussians", type=int, default=50_000, help="per scene")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--profile", action="store_true", help="also print where the iteration's device time goes")
    p.add_argument("--matmul-precision", choices=["highest", "high"], default="highest",
                   help="torch.set_float32_matmul_precision: 'high' lets CUDA GEMMs use TF32; compare the "
                        "first loss of two runs to see whether the results keep")
    a = p.parse_args()
    torch.set_float32_matmul_precision(a.matmul_precision)
    torch.manual_seed(0)
    cams = wg.Cameras.from_rig("table4", width=a.width, height=a.height)
    samples = [synthetic_sample(a.gaussians, a.future, cams, a.device, seed) for seed in range(a.batch)]
    cfg = build(TrainConfig, {**paper, "batch_size": a.batch, "future": a.future, "scenarios": ("bowling",)})
    model = wg.DynamicsModel().to(a.device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.optimizer.lr, weight_decay=cfg.optimizer.weight_decay)

    def iteration():
        loss = batch_loss(model, samples, cfg).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    first_loss = float(batch_loss(model, samples, cfg).mean())  # before any update: comparable across runs
    t = median_time(iteration, a.device, a.repeats)
    mem = peak_memory(iteration, a.device)
    iterations = cfg.epochs * PAPER_TRAIN_SCENES * cfg.samples_per_scene / a.batch
    name = torch.cuda.get_device_name() if a.device.startswith("cuda") else "CPU"
    print(f"# one training iteration on {a.device}: {name}\n")
    print("| B | K | views | image | Gaussians / scene | matmul precision | first loss | iteration [s] | "
          f"peak memory [MiB] | paper-scale training ({cfg.epochs} epochs x {PAPER_TRAIN_SCENES} scenes) [h] |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    print(f"| {a.batch} | {a.future} | {len(cams)} | {a.width}x{a.height} | {a.gaussians:,} | {a.matmul_precision} | "
          f"{first_loss:.6g} | {t:.3f} | {mem:.0f} | {iterations * t / 3600:.1f} ({iterations:,.0f} iterations) |")
    if a.profile:
        print("\n# where one iteration's time goes\n")
        print(kernel_table(iteration, a.device))


if __name__ == "__main__":
    main()
