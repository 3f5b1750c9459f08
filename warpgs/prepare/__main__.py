"""python -m warpgs.prepare RAW_SCENE --out SCENE: multi-view recordings -> training data.

See :mod:`warpgs.prepare.pipeline` for the steps and :mod:`warpgs.data.raw` for the input layout.
Every :class:`~warpgs.prepare.PrepareConfig` field is a flag (``--max-gaussians 8000``).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from ..utils.cli import add_debug_flag, one_line_errors
from .pipeline import PrepareConfig, prepare_scene

__all__ = ["main"]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m warpgs.prepare", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("raw_scene", type=Path, help="raw scene folder (camera_meta.json, rgb/, depth/, masks/, tracks/)")
    p.add_argument("--out", type=Path, required=True, help="scene folder to write (replaced when complete)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    for f in dataclasses.fields(PrepareConfig):
        p.add_argument("--" + f.name.replace("_", "-"), type=type(f.default), default=f.default,
                       help=f"PrepareConfig.{f.name} (default {f.default})")
    add_debug_flag(p)
    a = p.parse_args(argv)
    with one_line_errors(p, a.debug):
        _prepare(a)


def _prepare(a) -> None:
    config = PrepareConfig(**{f.name: getattr(a, f.name) for f in dataclasses.fields(PrepareConfig)})
    report = prepare_scene(a.raw_scene, a.out, config, progress=not a.quiet)
    print(f"{a.out}: {report['objects']} objects, {report['frames']} frames, {len(report['warnings'])} warnings")
    print("| step | seconds |\n|---|---|")
    for name, seconds in report["timings"].items():
        print(f"| {name} | {seconds:.1f} |")
    psnr = [p for per_view in report["psnr"].values() for p in per_view.values()]
    if psnr:
        print(f"splat PSNR on the input views: min {min(psnr):.2f} dB, mean {sum(psnr) / len(psnr):.2f} dB")


if __name__ == "__main__":
    main()
