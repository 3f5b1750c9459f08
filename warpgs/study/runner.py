"""The study's runs: its row sets (TrainConfig overrides on a common base), the bases, and the runner that
trains and evaluates every (scenario, row, seed) into its own run folder, resuming what is there."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import multiprocessing as mp
import time
from pathlib import Path

from ..eval import evaluate_run
from ..train import PRESETS, TrainConfig, train
from ..train.loop import deadline_after
from ..utils.checks import check_int
from ..utils.distributed import resolve_device
from ..utils.typed_config import build, merge

__all__ = ["ABLATION_ROWS", "RESULT_ROWS", "ROW_SETS", "SCALES", "finished_runs", "row_overrides", "run_folder",
           "run_study", "scaling_rows"]

# The paper's ablation table, top to bottom (Pos. loss, Rend. loss, O-centric, Disc. ID, P. fit, HEM),
# then GS-Dynamics*. Per-scenario overrides: {"scenario": {...}}.
ABLATION_ROWS: dict[str, dict] = {
    "not object-centric": {"model": {"object_centric": False}},
    "no pose fitting": {"model": {"pose_fitting": False}},
    "soft IDs": {"id_mode": "soft"},
    "no position loss": {"loss": {"lambda_pos": 0.0}},
    "no rendering loss": {"loss": {"lambda_rend": 0.0}},
    "warpgs (uniform sampling)": {},
    "warpgs (HEM)": {"hard_example_mining": True},
    "GS-Dynamics*": {"model": {"architecture": "gs_dynamics"},
                     "bowling": {"model": {"gs_dynamics": {"grid_size": 0.04, "radius": 0.08}}},
                     "cube_stacks": {"model": {"gs_dynamics": {"grid_size": 0.02, "radius": 0.05}}}},
}

# docs/results.md: the trained model beside GS-Dynamics* trained the same way (HEM on in both).
RESULT_ROWS: dict[str, dict] = {"warpgs": {"hard_example_mining": True},
                                "GS-Dynamics*": {**ABLATION_ROWS["GS-Dynamics*"], "hard_example_mining": True}}
ROW_SETS = {"ablation": ABLATION_ROWS, "results": RESULT_ROWS}


def scaling_rows(counts: list[int]) -> dict[str, dict]:
    """Rows of the scaling curve: the model trained on the first N training scenes, for each N."""
    return {f"warpgs, {n} train scenes": {"train_scenes": n, "hard_example_mining": True} for n in counts}


# Common bases: every row starts from one of these (uniform sampling; rows switch HEM on).
SCALES = {
    "cpu": {**PRESETS["quick"], "epochs": 2, "samples_per_scene": 2, "hard_example_mining": False, "evaluate": False},
    "paper": {**PRESETS["paper"], "hard_example_mining": False, "evaluate": False},
}


def row_overrides(row: dict, scenario: str) -> dict:
    """A row's TrainConfig overrides on ``scenario``: its common ones, then its ``{scenario: {...}}`` ones."""
    common = {k: v for k, v in row.items() if k not in ("bowling", "cube_stacks")}
    return merge(common, row.get(scenario, {}))


def _row_config(base: dict, row: dict, scenario: str, seed: int, data: str | None) -> TrainConfig:
    values = merge(base, row_overrides(row, scenario))
    return build(TrainConfig, {**values, "scenarios": (scenario,), "seed": seed, "data": data})


def _train_and_evaluate(values: dict, run: str, references: bool, minutes: float | None, log: str | None,
                        progress: bool) -> None:
    """One study run: train (resuming what is there) and, once its last epoch is done, evaluate it.
    ``log``: a file that takes the run's output (a run in a process of its own)."""
    with contextlib.ExitStack() as stack:
        if log is not None:
            out = stack.enter_context(open(log, "a"))
            stack.enter_context(contextlib.redirect_stdout(out))
            stack.enter_context(contextlib.redirect_stderr(out))
        cfg = build(TrainConfig, values)
        run = Path(run)
        train(cfg, run, resume=(run / "config.json").is_file(), progress=progress, stop_after_minutes=minutes)
        if (run / "model.pt").is_file():  # the last epoch is done (a stopped run has none yet)
            # The reference predictors are deterministic: evaluated by one run a scenario.
            start = time.perf_counter()
            evaluate_run(run, progress=False, device=resolve_device(cfg.device), videos=False, references=references)
            print(f"evaluated {run} in {time.perf_counter() - start:.0f} s"
                  f"{' (with the reference predictors)' if references else ''}", flush=True)


def run_study(rows: dict[str, dict], base: dict, scenarios: list[str], seeds: list[int], runs: Path,
              data: str | None = None, progress: bool = True, parallel: int = 1,
              stop_after_minutes: float | None = None) -> dict:
    """Train and evaluate every (scenario, row, seed) not finished yet; returns {scenario: {row: [eval, ...]}}
    of the finished runs (all of them unless the time budget ran out first).

    ``parallel``: runs trained at once, each in a process of its own (its output in ``<run>/train.log``);
    runs of small batches may share one GPU better than one run uses it (not measured yet). ``stop_after_minutes``:
    the budget of this call; runs still training when it ends checkpoint and stop, runs not started wait,
    and calling again with the same arguments goes on from there.
    """
    parallel = check_int("parallel", parallel)
    deadline = deadline_after(stop_after_minutes)
    jobs = [(scenario, name, seed, run_folder(runs, scenario, name, seed))
            for scenario in scenarios for name in rows for seed in seeds]
    pending = []
    for scenario, name, seed, run in jobs:
        if not (run / "eval.json").is_file():
            references = name == next(iter(rows)) and seed == seeds[0]  # the run the report reads them from
            values = dataclasses.asdict(_row_config(base, rows[name], scenario, seed, data))
            pending.append((f"{scenario} / {name} / seed {seed}", values, run, references))

    def minutes_left() -> float | None:
        return None if deadline is None else (deadline - time.monotonic()) / 60.0

    def out_of_time() -> bool:
        return deadline is not None and minutes_left() <= 0

    if parallel == 1:
        for k, (label, values, run, references) in enumerate(pending):
            if out_of_time():
                break
            if progress:
                print(f"[{k + 1}/{len(pending)} to do] {label} -> {run}", flush=True)
            _train_and_evaluate(values, str(run), references, minutes_left(), None, progress)
    else:
        context = mp.get_context("spawn")  # each run's own CUDA context and Warp state
        running: list = []
        queue = list(pending)
        while queue or running:
            while queue and len(running) < parallel and not out_of_time():
                label, values, run, references = queue.pop(0)
                run.mkdir(parents=True, exist_ok=True)
                log = str(run / "train.log")
                process = context.Process(target=_train_and_evaluate,
                                          args=(values, str(run), references, minutes_left(), log, True))
                process.start()
                running.append((label, run, process))
                if progress:
                    print(f"started {label} -> {run} (output in {run / 'train.log'})", flush=True)
            if out_of_time():
                queue = []
            for entry in list(running):
                label, run, process = entry
                if process.exitcode is None:
                    continue
                running.remove(entry)
                if progress or process.exitcode:
                    state = "finished" if (run / "eval.json").is_file() else \
                        "stopped by the time budget" if process.exitcode == 0 else \
                        f"FAILED (exit code {process.exitcode}, see {run / 'train.log'})"
                    print(f"{state}: {label}", flush=True)
            time.sleep(0.5)
    results = finished_runs(rows, scenarios, seeds, runs)
    unfinished = [str(run) for _, _, _, run in jobs if not (run / "eval.json").is_file()]
    if unfinished and progress:
        print(f"{len(unfinished)} of {len(jobs)} runs not finished (run the same command again to go on): "
              + ", ".join(unfinished), flush=True)
    return results


def finished_runs(rows: dict[str, dict], scenarios: list[str], seeds: list[int], runs: Path) -> dict:
    """{scenario: {row: [eval, ...]}} of the runs under ``runs`` that have been evaluated."""
    results: dict = {}
    for scenario in scenarios:
        for name in rows:
            for seed in seeds:
                path = run_folder(runs, scenario, name, seed) / "eval.json"
                if path.is_file():
                    results.setdefault(scenario, {}).setdefault(name, []).append(
                        json.loads(path.read_text())[scenario])
    return results


def run_folder(runs: Path, scenario: str, row: str, seed: int) -> Path:
    """The run folder of one (scenario, row, seed) under ``runs``: runs/scenario/row_slug/seedN."""
    slug = "".join(c if c.isalnum() else "_" for c in row.lower()).strip("_")
    return Path(runs) / scenario / slug / f"seed{seed}"
