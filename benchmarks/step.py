"""warpgs.step benchmark: one learned dynamics step vs the number of Gaussians.

The scene is a collapsing tower of 10 cubes (8 cm) whose surfaces carry the
Gaussians, so every level of the U-Net has contacts. Prints median time and
peak memory (see common.py) per size, on CUDA also with the step captured in a
CUDA graph (``wg.step(..., graph=True)``: the first call plans and captures, the
timed calls replay; its memory column is the replay's, the graph's own pool aside).

    python benchmarks/step.py --device cuda --sizes 10000 100000 1000000
"""

from __future__ import annotations

import argparse

import torch
import warp as wp
from common import kernel_table, median_time, peak_memory

import warpgs as wg
from warpgs.core.ops import neighbors
from warpgs.core.ops.neighbors import KNN_MAX_STAGES
from warpgs.model.config import ModelConfig
from warpgs.model.hierarchy import PAIRS, build_hierarchy
from warpgs.utils.bridge import torch_stream
from warpgs.utils.checks import trusted_values

MODELS = {"default": ModelConfig, "paper": ModelConfig.paper}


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


def knn_pair_table(model, state, device: str, repeats: int, sweep: bool = False) -> str:
    """Median time of each level pair's search, with the stages the step plans for it; ``sweep``: also
    at every stage count (the plan's cost model against the device)."""
    x = wp.to_torch(state.positions)
    identity = torch.tensor([1.0, 0.0, 0.0, 0.0], device=x.device).expand(x.shape[1], 4)  # plan reads no rotation
    plan = model.plan(x, identity, wp.to_torch(state.object_ids))
    ids = torch.eye(plan.num_objects, device=x.device)[wp.to_torch(state.object_ids)]
    cfg = model.config
    with trusted_values(), torch.no_grad():
        levels = build_hierarchy(x[2], ids, plan.offsets, cfg, dict(plan.knn_stages)).levels
        swept = [f"{j} stages [ms]" for j in range(1, KNN_MAX_STAGES + 1)] if sweep else []
        rows = ["| " + " | ".join(["pair", "queries", "points", "radius [m]", "stages", "time [ms]", *swept]) + " |",
                "|" + "---|" * (6 + len(swept))]
        for q, s in PAIRS:
            radius = max(cfg.radii[q], cfg.radii[s])
            src, qry = levels[s], levels[q]

            def search(stages):
                return lambda: wg.ops.knn(src.positions, cfg.k[q], radius, offsets=src.offsets,
                                          queries=qry.positions, query_offsets=qry.offsets, stages=stages)
            stages = plan.knn_stages[(q, s)]
            times = [median_time(search(stages), device, repeats)]
            times += [median_time(search(j), device, repeats) for j in range(1, KNN_MAX_STAGES + 1)] if sweep else []
            rows.append(f"| {q} <- {s} | {len(qry.positions):,} | {len(src.positions):,} | {radius} | {stages} | "
                        + " | ".join(f"{t * 1e3:.3f}" for t in times) + " |")
            if sweep:
                costs = modelled_costs(src, qry, cfg.k[q], radius)
                rows.append(f"| {q} <- {s}: modelled work / least | | | | {1 + int(costs.argmin())} | | "
                            + " | ".join(f"{c:.2f}" for c in (costs / costs.min()).tolist()) + " |")
    return "\n".join(rows)


def modelled_costs(src, qry, k: int, radius: float) -> torch.Tensor:
    """The stage plan's modelled work of the search ``qry`` -> ``src`` at each stage count
    (``neighbors._stage_costs`` over the plan's query sample), to set beside the device's times."""
    pts, qs, _ = neighbors._prepare_search(src.positions, radius, src.offsets, qry.positions, qry.offsets)
    with torch_stream(pts.device) as wd:
        return neighbors._knn_stage_costs(neighbors._cell_grid(pts, radius, radius, wd), qs, radius, k, wd)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--model", choices=sorted(MODELS), default="default",
                        help="default: ModelConfig(); paper: ModelConfig.paper() (k = 32 / 16 / 8, 0.15 m radii)")
    parser.add_argument("--profile", type=int, nargs="+", default=[], metavar="N",
                        help="also print where the device time of one step of N Gaussians goes")
    parser.add_argument("--knn-pairs", type=int, nargs="+", default=[], metavar="N",
                        help="also time the step's knn search of each level pair at N Gaussians")
    parser.add_argument("--stage-sweep", action="store_true",
                        help="with --knn-pairs: also time each pair at every stage count 1 .. KNN_MAX_STAGES")
    args = parser.parse_args()
    torch.manual_seed(0)
    config = MODELS[args.model]()
    model = wg.DynamicsModel(config).eval().to(args.device)
    name = torch.cuda.get_device_name() if args.device.startswith("cuda") else "CPU (Warp runs one thread)"
    print(f"# warpgs.step on {args.device}: {name}, {args.model} ModelConfig "
          f"(k = {config.k}, radii {config.radii} m)\n")
    graphs = args.device.startswith("cuda")
    print("| N Gaussians | time per step [ms] | peak memory [MiB] | Gaussians per second "
          "| captured: time per step [ms] | captured: Gaussians per second |")
    print("|---|---|---|---|---|---|")
    for n in args.sizes:
        state = tower(n, args.device)
        out = state.zeros_like()
        run = lambda: wg.step(model, state, out)  # noqa: E731
        t = median_time(run, args.device, args.repeats)
        mem = peak_memory(run, args.device)
        captured = "n/a (CPU) | n/a"
        if graphs:
            replay = lambda: wg.step(model, state, out, graph=True)  # noqa: E731
            tg = median_time(replay, args.device, args.repeats)
            captured = f"{tg * 1e3:.2f} | {n / tg:,.0f}"
        print(f"| {n:,} | {t * 1e3:.2f} | {mem:.1f} | {n / t:,.0f} | {captured} |", flush=True)
    for n in args.knn_pairs:
        print(f"\n# the step's knn searches at {n:,} Gaussians (query level <- source level; 0 dense, 1 = 2 cm, "
              f"2 = 5 cm)\n")
        print(knn_pair_table(model, tower(n, args.device), args.device, args.repeats, args.stage_sweep), flush=True)
    for n in args.profile:
        state = tower(n, args.device)
        out = state.zeros_like()
        print(f"\n# one step of {n:,} Gaussians\n")
        print(kernel_table(lambda: wg.step(model, state, out), args.device), flush=True)


if __name__ == "__main__":
    main()
