"""The `quick` preset's training step on the CPU: seconds a step and where they go, per torch thread count.

Each row is a fresh process (torch's OpenMP pool is sized once) training README's default run on the
embedded default data for ``--steps`` optimizer steps after ``--warmup``; every ``wp.launch`` is
timed, so the table shows the masked aggregate's share of the step. Run with nothing else on the
machine: a second job doubles every number.

    python benchmarks/cpu_step.py --threads 2 1 --steps 30
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

AGGREGATE = ("aggregate_forward_kernel", "aggregate_backward_x_kernel", "aggregate_backward_wm_kernel",
             "aggregate_forward_rows_kernel", "aggregate_backward_rows_kernel")


def measure(steps: int, warmup: int) -> dict:
    """Train ``warmup`` then ``steps`` steps in a temporary run folder; wall time and kernel time."""
    import warp as wp

    from warpgs.train import config_from_args, train

    seconds: dict[str, float] = defaultdict(float)
    real_launch = wp.launch

    def timed(kernel, dim, *args, **kwargs):
        start = time.perf_counter()
        out = real_launch(kernel, dim, *args, **kwargs)
        seconds[kernel.key] += time.perf_counter() - start
        return out

    wp.launch = timed  # warpgs's launches go through warp's module attribute
    cfg = config_from_args("quick", None, ["evaluate=false", "validation_scenes=0"], None)
    with tempfile.TemporaryDirectory() as tmp:
        train(cfg, Path(tmp) / "warm", stop_after_steps=warmup, progress=False)
        seconds.clear()
        start = time.perf_counter()
        train(cfg, Path(tmp) / "run", stop_after_steps=steps, progress=False)
        wall = time.perf_counter() - start
    return {"step": wall / steps, "aggregate": sum(seconds[k] for k in AGGREGATE) / steps,
            "kernels": sum(seconds.values()) / steps}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, nargs="+", default=[2, 1], help="torch threads of each row")
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--measure", action="store_true", help=argparse.SUPPRESS)  # one row, in this process
    a = p.parse_args()
    if a.measure:
        print(json.dumps(measure(a.steps, a.warmup)))
        return
    print(f"# the quick preset's training step on the CPU ({os.cpu_count()} cores), {a.steps} steps after "
          f"{a.warmup}\n")
    print("| torch threads | s / step | Warp kernels [s / step] | masked aggregate [s / step] |")
    print("|---|---|---|---|")
    for threads in a.threads:
        env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
        out = subprocess.run([sys.executable, __file__, "--measure", "--steps", str(a.steps), "--warmup",
                              str(a.warmup)], env=env, capture_output=True, text=True, check=True)
        row = json.loads(out.stdout.strip().splitlines()[-1])
        print(f"| {threads} | {row['step']:.3f} | {row['kernels']:.3f} | {row['aggregate']:.3f} |")


if __name__ == "__main__":
    main()
