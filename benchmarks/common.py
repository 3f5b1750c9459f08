"""Timing and peak-memory helpers shared by the benchmark scripts."""

from __future__ import annotations

import os
import resource
import statistics
import sys
import threading
import time

# A fixed glibc mmap threshold keeps every tensor over 64 KiB in its own mapping, returned to the
# OS when freed, so resident memory measures what a call needs (the dynamic threshold would keep
# freed blocks resident). It must be set before the process starts: re-run this script with it.
if "MALLOC_MMAP_THRESHOLD_" not in os.environ and sys.platform.startswith("linux"):
    os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536"})

import torch  # noqa: E402


def sync(device: str) -> None:
    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


def median_time(fn, device: str, repeats: int) -> float:
    """Median wall time [s] of ``fn()`` after one warm-up call (kernel compile / module load)."""
    fn()
    sync(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize()


def peak_memory(fn, device: str) -> float:
    """Peak memory [MiB] ``fn()`` needs beyond what is allocated before it.

    CUDA: torch's peak allocation. CPU: the rise of resident memory, sampled every
    millisecond (see the mmap threshold above).
    """
    sync(device)
    if str(device).startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        fn()
        sync(device)
        return (torch.cuda.max_memory_allocated() - base) / 2**20
    before = _rss()
    peak = [before]
    done = threading.Event()

    def sample():
        while not done.is_set():
            peak[0] = max(peak[0], _rss())
            time.sleep(1e-3)

    sampler = threading.Thread(target=sample)
    sampler.start()
    try:
        fn()
    finally:
        done.set()
        sampler.join()
    return (max(peak[0], _rss()) - before) / 2**20


def kernel_table(fn, device: str, rows: int = 15) -> str:
    """Markdown table of the ``rows`` kernels (torch's and Warp's) that take most of ``fn()``'s
    device time, from one profiled call after a warm-up, and the total kernel count."""
    from torch.profiler import ProfilerActivity, profile

    fn()
    sync(device)
    cuda = str(device).startswith("cuda")
    with profile(activities=[ProfilerActivity.CUDA] if cuda else [ProfilerActivity.CPU]) as prof:
        fn()
        sync(device)
    events = [e for e in prof.key_averages() if (e.device_time_total if cuda else e.self_cpu_time_total) > 0]
    key = (lambda e: e.device_time_total) if cuda else (lambda e: e.self_cpu_time_total)
    events.sort(key=key, reverse=True)
    total = sum(key(e) for e in events)
    lines = [f"{sum(e.count for e in events)} {'kernel launches' if cuda else 'op calls'}, "
             f"{total / 1e3:.2f} ms of {'GPU' if cuda else 'CPU'} time",
             "", "| kernel | calls | time [ms] | share |", "|---|---|---|---|"]
    for e in events[:rows]:
        lines.append(f"| {e.key[:70]} | {e.count} | {key(e) / 1e3:.3f} | {key(e) / total:.1%} |")
    return "\n".join(lines)
