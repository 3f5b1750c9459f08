"""Rasteriser benchmark: warpgs.render forward and forward+backward, 4 views, beside gsplat.

Prints one markdown table of median time and peak memory (see common.py). The scene is a
tabletop volume of Gaussians seen by the shipped 4-camera rig; gsplat (when
importable) renders the same scene with the same cameras in the same process,
and the table reports the time ratio and the largest pixel difference.

    python benchmarks/raster.py                              # CPU: 20k Gaussians at 320x240
    python benchmarks/raster.py --device cuda --sizes 100000 1000000 --width 640 --height 480 --profile 100000
"""

from __future__ import annotations

import argparse
import contextlib

import torch
from common import kernel_table, median_time, peak_memory

import warpgs as wg
from warpgs.utils.checks import trusted_values


def make_scene(n: int, device: str, seed: int = 0) -> wg.Gaussians:
    """n Gaussians in a 0.5 x 0.5 x 0.25 m box on the table, sized so the box is covered a few times over."""
    gen = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=gen) - torch.tensor([0.5, 0.5, 0.0])) * torch.tensor([0.5, 0.5, 0.25])
    scale = 0.01 * (20_000 / n) ** (1 / 3)  # keeps the projected coverage similar across sizes
    log_scales = torch.log(scale * (0.5 + torch.rand(n, 3, generator=gen)))
    return wg.Gaussians(means, torch.randn(n, 4, generator=gen), log_scales, torch.randn(n, generator=gen) + 1.0,
                        0.3 * torch.randn(n, 16, 3, generator=gen)).to(device)


def measure(fn, device: str, repeats: int) -> tuple[float, float]:
    return median_time(fn, device, repeats), peak_memory(fn, device)


def warpgs_runner(g: wg.Gaussians, cams: wg.Cameras, backward: bool, trusted: bool = True):
    """warpgs.render as the training loop calls it (``trusted``: inside ``trusted_values()``, no
    host reads for NaN scans), or as a user's first call, with them."""
    fields = [t.detach().clone().requires_grad_(backward) for t in (g.means, g.quats, g.log_scales,
                                                                    g.logit_opacities, g.sh)]

    def run():
        with trusted_values() if trusted else contextlib.nullcontext():
            out = wg.render(wg.Gaussians(*fields), cams)
        if backward:
            (out.rgb.sum() + out.alpha.sum()).backward()
        return out.rgb
    return run


def gsplat_runner(g: wg.Gaussians, cams: wg.Cameras, backward: bool):
    import gsplat

    fields = [t.detach().clone().requires_grad_(backward) for t in (g.means, g.quats, g.log_scales,
                                                                    g.logit_opacities, g.sh)]

    def run():
        means, quats, log_scales, logits, sh = fields
        rgb, alpha, _ = gsplat.rasterization(means, quats, log_scales.exp(), torch.sigmoid(logits), sh,
                                             cams.w2c, cams.K, cams.width, cams.height, sh_degree=3,
                                             near_plane=0.01, eps2d=0.3, rasterize_mode="classic")
        if backward:
            (rgb.sum() + alpha.sum()).backward()
        return rgb
    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--sizes", type=int, nargs="+", default=[20_000])
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--profile", type=int, nargs="+", default=[], metavar="N",
                        help="also print where the device time of each implementation's passes at N Gaussians goes")
    args = parser.parse_args()
    cams = wg.Cameras.from_rig("table4", width=args.width, height=args.height, radius=0.7,
                               elevation=0.5).to(args.device)
    try:
        import gsplat  # noqa: F401
        have_gsplat = args.device.startswith("cuda")
    except ImportError:
        have_gsplat = False
    name = torch.cuda.get_device_name() if args.device.startswith("cuda") else "CPU (Warp runs one thread)"
    print(f"# rasteriser on {args.device}: {name}, 4 views at {args.width}x{args.height}\n")
    print("| N | pass | implementation | time [ms] | peak memory [MiB] | time / warpgs | max abs rgb diff |")
    print("|---|---|---|---|---|---|---|")
    for n in args.sizes:
        g = make_scene(n, args.device)
        for backward in (False, True):
            label = "fwd+bwd" if backward else "fwd"
            ours = warpgs_runner(g, cams, backward)
            t, mem = measure(ours, args.device, args.repeats)
            print(f"| {n:,} | {label} | warpgs (as training calls it) | {t * 1e3:.2f} | {mem:.1f} | 1.00x | |",
                  flush=True)
            tc, memc = measure(warpgs_runner(g, cams, backward, trusted=False), args.device, args.repeats)
            print(f"| {n:,} | {label} | warpgs, with value checks | {tc * 1e3:.2f} | {memc:.1f} | {tc / t:.2f}x | |",
                  flush=True)
            if have_gsplat:
                theirs = gsplat_runner(g, cams, backward)
                tg, memg = measure(theirs, args.device, args.repeats)
                diff = float((ours() - theirs()).detach().abs().max())
                print(f"| {n:,} | {label} | gsplat 1.5.3 | {tg * 1e3:.2f} | {memg:.1f} | {tg / t:.2f}x | {diff:.2e} |",
                      flush=True)
    for n in args.profile:
        g = make_scene(n, args.device)
        runners = {"warpgs": warpgs_runner, "gsplat 1.5.3": gsplat_runner} if have_gsplat else {"warpgs": warpgs_runner}
        for impl, runner in runners.items():
            for backward in (False, True):
                print(f"\n# {impl} {'fwd+bwd' if backward else 'fwd'}, {n:,} Gaussians\n")
                print(kernel_table(runner(g, cams, backward), args.device), flush=True)


if __name__ == "__main__":
    main()
