"""The training loader between passes: how long a pass (an epoch, or hard-example scoring) waits for its
first batch and how long its workers take to stop, for workers started every pass (GPUs visible to them,
or hidden) against the run-long workers of warpgs.train (``_WindowReader``).

On CUDA the workers are spawned. Between the epochs of a GS-Dynamics* run on an H200 (12 workers,
paper-320-varied bowling) 60-130 s passed against ~20 s of training per epoch; this measures where.

    python benchmarks/loader.py --device cuda --workers 12
    python benchmarks/loader.py --device cpu --workers 2 --scenes 2 --passes 2   # a check, forked workers
"""

from __future__ import annotations

import argparse
import functools
import tempfile
import time
from pathlib import Path

import torch

from warpgs.data import SceneDataset
from warpgs.data.generate import generate_dataset
from warpgs.train.loop import _as_is, _Keys, _loader_worker, _WindowReader, _Windows
from warpgs.utils.bridge import warp_device


def _worker_seeing_gpus(_worker: int, spawned: bool) -> None:
    """What a worker did before the reader hid the GPUs from it: one thread, nothing hidden."""
    torch.set_num_threads(1)
    if spawned:  # as _loader_worker: a forked worker leaves OpenCV's pool alone
        import cv2

        cv2.setNumThreads(1)


def _per_pass_loader(datasets, keys, workers: int, context: str | None, hide_gpus: bool):
    sampler = _Keys()
    sampler.keys = keys
    init = functools.partial(_loader_worker if hide_gpus else _worker_seeing_gpus, spawned=context == "spawn")
    return torch.utils.data.DataLoader(_Windows(datasets), batch_size=None, sampler=sampler, num_workers=workers,
                                       collate_fn=_as_is, worker_init_fn=init, prefetch_factor=4,
                                       multiprocessing_context=context)


def _time_pass(batches, count: int) -> tuple[float, float]:
    """(seconds to the first batch, seconds for the rest) of a pass of ``count`` batches, taken as the
    training loop takes them: the loop stops after the last, never asking the loader for one more."""
    start = time.perf_counter()
    next(batches)
    first = time.perf_counter() - start
    for _ in range(count - 1):
        next(batches)
    return first, time.perf_counter() - start - first


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--workers", type=int, default=12)
    p.add_argument("--scenes", type=int, default=6, help="generated bowling scenes (320 x 240, 24 frames)")
    p.add_argument("--batch", type=int, default=12)
    p.add_argument("--passes", type=int, default=3)
    p.add_argument("--data", type=Path, help="a data root to read instead of generating one")
    a = p.parse_args()
    if a.workers < 1 or a.scenes < 1 or a.batch < 1 or a.passes < 1:
        p.error("--workers, --scenes, --batch and --passes: expected >= 1")
    device = torch.device(a.device)
    warp_device(device)  # Warp and torch hold the device in this process, as in training
    torch.zeros(1, device=device)
    with tempfile.TemporaryDirectory() as tmp:
        root = a.data
        if root is None:
            root = Path(tmp)
            start = time.perf_counter()
            generate_dataset(root, "bowling", "train", a.scenes, seed=3, width=320, height=240, num_frames=24,
                             workers=min(a.scenes, 16), device=a.device, progress=False)
            print(f"generated {a.scenes} scenes in {time.perf_counter() - start:.1f} s (Warp's compile included "
                  f"on a bare machine)", flush=True)
        ds = SceneDataset(root, "bowling", "train", 3, verbose=False, labels=False)
        ds[0]  # Warp compiles the reader's CPU kernels here once, not in every worker (a campaign's build does)
        keys = [(0, [(b * a.batch + i) % len(ds) for i in range(a.batch)]) for b in range(max(4, len(ds) // a.batch))]
        context = "spawn" if device.type == "cuda" else None
        print(f"# loader on {a.device}: {a.passes} passes of {len(keys)} batches of {a.batch} windows, {a.workers} "
              f"workers{' (spawned)' if context else ''}, {len(ds.scenes)} scenes\n")
        print(f"| loader | first batch of pass 1 [s] | first batch of a later pass, worst [s] | rest of a pass [s] | "
              f"workers stopping, worst [s] | waits over {a.passes} passes [s] |")
        print("|---|---|---|---|---|---|", flush=True)
        reader = _WindowReader([ds], a.workers, device)  # first: the path training takes
        firsts, reads = [], []
        for _ in range(a.passes):
            first, rest = _time_pass(reader.read(keys), len(keys))
            firsts.append(first), reads.append(rest)
        start = time.perf_counter()
        reader.close()
        stop = time.perf_counter() - start
        _row("run-long workers (warpgs.train)", firsts, reads, [stop])
        for label, hide in (("workers every pass, GPUs hidden", True),
                            ("workers every pass, GPUs visible to them", False)):
            firsts, reads, stops = [], [], []
            for _ in range(a.passes):
                batches = iter(_per_pass_loader([ds], keys, a.workers, context, hide))
                first, rest = _time_pass(batches, len(keys))
                start = time.perf_counter()
                del batches  # the pass's workers stop
                firsts.append(first), reads.append(rest), stops.append(time.perf_counter() - start)
            _row(label, firsts, reads, stops)


def _row(label: str, firsts: list[float], reads: list[float], stops: list[float]) -> None:
    later = f"{max(firsts[1:]):.2f}" if len(firsts) > 1 else "n/a"
    print(f"| {label} | {firsts[0]:.2f} | {later} | {sum(reads) / len(reads):.2f} | {max(stops):.2f} | "
          f"{sum(firsts) + sum(stops):.2f} |", flush=True)


if __name__ == "__main__":
    main()
