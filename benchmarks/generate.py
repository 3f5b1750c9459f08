"""Time the simulated benchmark's generation: scenes a second and disk per scene, per image size.

Each row builds ``--scenes`` scenes in a fresh folder (bowling and cube stacks in the paper's
proportion, 292 : 210) with the ``--benchmark`` spec's settings at one image size and Gaussian
count, over ``--workers`` processes: the wall time includes starting the workers (imports, CUDA
contexts), as a rebuild pays it. Warp's kernels are compiled before the first row (that time is
printed: a bare machine pays it once per rebuild, an empty Warp kernel cache). The projection is
the spec's whole benchmark (502 scenes) at the measured rate, without the warm-up.

    python benchmarks/generate.py --device cpu --workers 1 --scenes 2 --sizes 160x120 320x240 640x480
    python benchmarks/generate.py --device cuda --workers 16 --scenes 64 --sizes 320x240 640x480
    python benchmarks/generate.py --device cpu --gamma-device cuda --workers 16 --scenes 64 --sizes 320x240
    python benchmarks/generate.py --scenes 2 --sizes 160x120 --gaussians-per-object 400 1000 2000 5000
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from warpgs.data.generate import BENCHMARKS, SCENE_PHASES, generate_benchmark


def _size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    return width, height


def _megabytes(root: Path) -> float:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file()) / 1e6


def _spec(base: dict, scenes: int, width: int, height: int, gaussians: int) -> dict:
    """``base``'s settings at one size and Gaussian count, for ``scenes`` train scenes in the paper's mix."""
    bowling = round(scenes * 292 / 502)
    split = {"bowling": {"train": bowling}, "cube_stacks": {"train": scenes - bowling}}
    return {**base, "name": "timing", "width": width, "height": height, "gaussians_per_object": gaussians,
            "scenes": {scenario: counts for scenario, counts in split.items() if counts["train"]}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--benchmark", default="paper", choices=sorted(BENCHMARKS), help="the settings timed")
    p.add_argument("--device", default="cpu", help="newton's simulation and rendering (and Gamma by default)")
    p.add_argument("--gamma-device", help="Gamma alone there (default: --device)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--scenes", type=int, default=2, help="per row; several per worker, or start-up dominates")
    p.add_argument("--sizes", type=_size, nargs="+", default=[(640, 480)], help="WIDTHxHEIGHT ...")
    p.add_argument("--gaussians-per-object", type=int, nargs="+", help="default: the spec's")
    a = p.parse_args()
    if a.scenes < 1:
        p.error("--scenes: expected >= 1")
    base = BENCHMARKS[a.benchmark]
    total = sum(n for splits in base["scenes"].values() for n in splits.values())
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        generate_benchmark(Path(tmp) / "warm-up", _spec(base, 2, 32, 24, 10), device=a.device, progress=False,
                           gamma_device=a.gamma_device)
        warm_up = time.perf_counter() - start
    print(f"{a.benchmark} settings ({base['num_frames']} gs/ frames a scene), device {a.device}, Gamma on "
          f"{a.gamma_device or a.device}, {a.workers} "
          f"worker(s); kernel compile / warm-up {warm_up:.1f} s\n")
    print(f"| size | Gaussians / object | scenes | wall [s] | scenes/s | s / scene | MB / scene "
          f"| {total} scenes [min] | {total} scenes [GB] | s a scene in a process: {', '.join(SCENE_PHASES)} |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for width, height in a.sizes:
        for gaussians in a.gaussians_per_object or [base["gaussians_per_object"]]:
            with tempfile.TemporaryDirectory() as tmp:
                root = Path(tmp) / "timing"
                start, seconds = time.perf_counter(), {}
                generate_benchmark(root, _spec(base, a.scenes, width, height, gaussians), a.workers, a.device,
                                   progress=False, gamma_device=a.gamma_device, seconds=seconds)
                wall = time.perf_counter() - start
                mb = _megabytes(root) / a.scenes
            phases = " / ".join(f"{seconds.get(name, 0.0) / a.scenes:.2f}" for name in SCENE_PHASES)
            print(f"| {width}x{height} | {gaussians} | {a.scenes} | {wall:.1f} | {a.scenes / wall:.3f} "
                  f"| {wall / a.scenes:.2f} | {mb:.1f} | {total * wall / a.scenes / 60:.1f} | {total * mb / 1e3:.1f} "
                  f"| {phases} |", flush=True)


if __name__ == "__main__":
    main()
