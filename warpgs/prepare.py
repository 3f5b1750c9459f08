"""python -m warpgs.prepare RAW_SCENE --out SCENE: multi-view recordings -> training data.

See :mod:`warpgs.data.prepare` for the steps and :mod:`warpgs.data.raw` for the input layout.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .data.prepare import PrepareConfig, prepare_scene

__all__ = ["main"]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m warpgs.prepare", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("raw_scene", type=Path, help="raw scene folder (camera_meta.json, rgb/, depth/, masks/, tracks/)")
    p.add_argument("--out", type=Path, required=True, help="scene folder to write (replaced when complete)")
    defaults = PrepareConfig()
    p.add_argument("--max-gaussians", type=int, default=defaults.max_gaussians, help="Gaussians a frame starts from")
    p.add_argument("--iterations", type=int, default=defaults.iterations, help="Adam steps per frame's splatting fit")
    p.add_argument("--device", default=defaults.device, help="auto, cpu or cuda[:i] for the splatting fits")
    a = p.parse_args(argv)
    report = prepare_scene(a.raw_scene, a.out, PrepareConfig(max_gaussians=a.max_gaussians, iterations=a.iterations,
                                                             device=a.device))
    print(f"{a.out}: {report['objects']} objects, {report['frames']} frames, {len(report['warnings'])} warnings")
    print("| step | seconds |\n|---|---|")
    for name, seconds in report["timings"].items():
        print(f"| {name} | {seconds:.1f} |")
    psnr = [p for per_view in report["psnr"].values() for p in per_view.values()]
    if psnr:
        print(f"splat PSNR on the input views: min {min(psnr):.2f} dB, mean {sum(psnr) / len(psnr):.2f} dB")


if __name__ == "__main__":
    main()
