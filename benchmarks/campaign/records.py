"""The campaign's finished runs outlive the machine that trained them: their records are kept in the
repository, and the bundled models count as finished runs.

    python benchmarks/campaign/records.py keep --benchmark paper-320-varied --runs RUNS
    python benchmarks/campaign/records.py restore --benchmark paper-320-varied --runs RUNS
    python benchmarks/campaign/records.py adopt --benchmark paper-320-varied --runs RUNS --data DATA \
        --rows ROWS.json --scenarios bowling --seeds 0 1 2 --device cuda

``keep`` copies each finished run's config.json, eval.json and metrics.jsonl (no checkpoint) from RUNS to
benchmarks/campaign/finished/<benchmark>/, the same relative folders. ``restore`` puts them back into
RUNS where a run is not finished there. ``adopt`` evaluates every bundled model of the campaign whose run
is not finished: one that trained on the benchmark's data spec, on one of the scenarios, at one of the
seeds, as exactly one row: its architecture and overrides, and the study's paper-scale base on the fields
that only other rows set (a row of no overrides does not claim a rigid-prior row's model). Its run
folder gets the model's training config and, evaluated on DATA's test split with the reference
predictors, eval.json, which
``warpgs.study`` reads as a finished run: a fresh machine evaluates it instead of training it again
(more than 154 s for the bundled warpgs bowling model on an H200; an adopted run has no metrics.jsonl, so
no learning curve). ``adopt --list`` only prints the run folders it would adopt into.

A run folder that holds an unfinished run of the same (scenario, row, seed), e.g. one begun again on a
new machine, is replaced, but only once its finished version is complete beside it.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import shutil
import time
from pathlib import Path

from warpgs.data.generate import BENCHMARKS
from warpgs.eval.evaluate import evaluate_checkpoint
from warpgs.model import ModelConfig, bundled_checkpoints, resolve_checkpoint
from warpgs.study.runner import SCALES, row_overrides, run_folder
from warpgs.train import TrainConfig
from warpgs.utils.atomic import atomic_write
from warpgs.utils.typed_config import build

FINISHED = Path(__file__).resolve().parent / "finished"
CAMPAIGN_ROWS = Path(__file__).resolve().parent / "both.json"
RECORDS = ("config.json", "eval.json", "metrics.jsonl")
_UNSET = object()


def _check_benchmark(benchmark: str) -> dict:
    if benchmark not in BENCHMARKS:
        raise ValueError(f"--benchmark: expected one of {sorted(BENCHMARKS)}, got {benchmark!r}")
    return BENCHMARKS[benchmark]


def _replace_with(run: Path, build) -> None:
    """Write a run folder beside ``run`` with ``build(folder)`` and only then put it in ``run``'s place."""
    staging = run.with_name(run.name + ".staging")
    shutil.rmtree(staging, ignore_errors=True)
    try:
        build(staging)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    if run.exists():
        shutil.rmtree(run)
    staging.rename(run)


def keep(benchmark: str, runs: Path, finished: Path = FINISHED) -> list[Path]:
    """Copy the records of every finished run under ``runs`` into ``finished/<benchmark>`` (a kept run's
    folder is replaced as a whole)."""
    _check_benchmark(benchmark)
    kept = []
    for evaluation in sorted(Path(runs).glob("*/*/seed*/eval.json")):
        run = evaluation.parent
        target = finished / benchmark / run.relative_to(runs)
        target.parent.mkdir(parents=True, exist_ok=True)
        _replace_with(target, functools.partial(_copy_records, run))
        kept.append(target)
    return kept


def _copy_records(run: Path, folder: Path) -> None:
    folder.mkdir()
    for name in RECORDS:
        if (run / name).is_file():
            shutil.copyfile(run / name, folder / name)


def restore(benchmark: str, runs: Path, finished: Path = FINISHED) -> list[Path]:
    """Put the kept records back into ``runs`` where a run is not finished there."""
    _check_benchmark(benchmark)
    restored = []
    for evaluation in sorted((finished / benchmark).glob("*/*/seed*/eval.json")):
        kept = evaluation.parent
        run = Path(runs) / kept.relative_to(finished / benchmark)
        if (run / "eval.json").is_file():
            continue
        run.parent.mkdir(parents=True, exist_ok=True)
        _replace_with(run, lambda folder, kept=kept: shutil.copytree(kept, folder))
        restored.append(run)
    return restored


def _holds(config: dict, overrides: dict) -> bool:
    """Whether ``config`` has every value of the (nested) ``overrides``."""
    return all(isinstance(config.get(k), dict) and _holds(config[k], v) if isinstance(v, dict)
               else config.get(k) == v for k, v in overrides.items())


def _leaf_paths(values: dict, prefix: tuple = ()) -> set[tuple]:
    return {path for k, v in values.items()
            for path in (_leaf_paths(v, prefix + (k,)) if isinstance(v, dict) and v else {prefix + (k,)})}


def _row_signatures(rows: dict, scenario: str) -> dict[str, dict]:
    """Each row's values, on ``scenario``, of every field some row sets: its own where it sets one, the
    study's paper scale (``SCALES["paper"]``) elsewhere. A model holds at most one row's signature, so a
    row of no overrides does not also claim the models of the rows that add one. The base does not hold
    run.sh's ``--set`` values (epochs, windows a scene, sampling, workers): a row that set one of those
    would make the other rows ask for the paper scale's value there, which no campaign model has."""
    base = dataclasses.asdict(build(TrainConfig, dict(SCALES["paper"])))
    on_scenario = {row: row_overrides(overrides, scenario) for row, overrides in rows.items()}
    paths = set().union(*(_leaf_paths(overrides) for overrides in on_scenario.values()))
    signatures = {}
    for row, overrides in on_scenario.items():
        signature = {}
        for path in paths:
            value, default = overrides, base
            for key in path:
                value = value.get(key, _UNSET) if isinstance(value, dict) else _UNSET
                default = default.get(key) if isinstance(default, dict) else None
            node = signature
            for key in path[:-1]:
                node = node.setdefault(key, {})
            node[path[-1]] = default if value is _UNSET else value
        signatures[row] = signature
    return signatures


def campaign_models(benchmark: str, rows: dict, scenarios: list[str], seeds: list[int]) -> list[tuple]:
    """(bundled name, its description, scenario, row, seed) of every bundled model that is a run of this
    campaign among ``scenarios`` and ``seeds`` and of one of ``rows``. A model is matched against every
    row of the campaign (``CAMPAIGN_ROWS``, then ``rows``), so a call that trains only some rows does not
    take another row's model for one of its own."""
    spec = _check_benchmark(benchmark)
    every = {**json.loads(CAMPAIGN_ROWS.read_text()), **rows}
    found = []
    for name in bundled_checkpoints():
        _, info = resolve_checkpoint(name)
        config, trained_on = info.get("train_config", {}), info.get("scenarios", [])
        if info.get("data", {}).get("spec") != spec["name"] or len(trained_on) != 1 \
                or trained_on[0] not in scenarios or config.get("seed") not in seeds:
            continue
        scenario = trained_on[0]
        architecture = config.get("model", {}).get("architecture")
        matching = []
        for row, signature in _row_signatures(every, scenario).items():
            row_architecture = row_overrides(every[row], scenario).get("model", {}).get(
                "architecture", ModelConfig().architecture)
            if row_architecture == architecture and _holds(config, signature):
                matching.append(row)
        if len(matching) == 1 and matching[0] in rows:
            found.append((name, info, scenario, matching[0], config["seed"]))
    return found


def pending_adoptions(benchmark: str, runs: Path, data: Path, rows: dict, scenarios: list[str],
                      seeds: list[int]) -> list[tuple[str, dict, str, Path]]:
    """(bundled name, its info, scenario, run folder) of the campaign's bundled models whose run folders
    under ``runs`` are not finished."""
    spec = _check_benchmark(benchmark)
    record = Path(data) / "benchmark.json"
    built = json.loads(record.read_text()).get("name") if record.is_file() else None
    if built != spec["name"]:
        raise ValueError(f"--data: {data} holds {built!r} (its benchmark.json), not {spec['name']!r}: the bundled "
                         f"models are scored on the campaign's own test split")
    pending = []
    for name, info, scenario, row, seed in campaign_models(benchmark, rows, scenarios, seeds):
        run = run_folder(runs, scenario, row, seed)
        if not (run / "eval.json").is_file():
            pending.append((name, info, scenario, run))
    return pending


def adopt_bundled(benchmark: str, runs: Path, data: Path, rows: dict, scenarios: list[str], seeds: list[int],
                  device: str = "cpu") -> list[Path]:
    """Evaluate the campaign's bundled models whose run folders under ``runs`` are not finished."""
    adopted = []
    for name, info, scenario, run in pending_adoptions(benchmark, runs, data, rows, scenarios, seeds):
        run.parent.mkdir(parents=True, exist_ok=True)

        def evaluate(folder: Path, name=name, info=info, scenario=scenario) -> None:
            folder.mkdir()
            with atomic_write(folder / "config.json") as tmp:
                tmp.write_text(json.dumps(info["train_config"], indent=1) + "\n")
            evaluate_checkpoint(name, data, folder, [scenario], progress=False, device=device, videos=False)

        print(f"adopting the bundled {name!r} as {run}: evaluating it on {data}", flush=True)
        start = time.perf_counter()
        _replace_with(run, evaluate)
        print(f"adopted {run}: a bundled model, evaluated in {time.perf_counter() - start:.0f} s", flush=True)
        adopted.append(run)
    return adopted


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("action", choices=("keep", "restore", "adopt"))
    p.add_argument("--benchmark", required=True, help=f"a name of {sorted(BENCHMARKS)}")
    p.add_argument("--runs", type=Path, required=True, help="the campaign's run folders")
    p.add_argument("--data", type=Path, help="adopt: the benchmark's data root (its test split scores the models)")
    p.add_argument("--rows", type=Path, help="adopt: the rows JSON the study trains")
    p.add_argument("--scenarios", nargs="+", default=["bowling", "cube_stacks"])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--device", default="cpu")
    p.add_argument("--list", action="store_true", help="adopt: only print the run folders it would adopt into")
    a = p.parse_args(argv)
    try:
        if a.action == "keep":
            for run in keep(a.benchmark, a.runs):
                print(f"kept {run}")
        elif a.action == "restore":
            for run in restore(a.benchmark, a.runs):
                print(f"restored {run} (finished on an earlier machine)")
        else:
            if a.data is None or a.rows is None:
                p.error("adopt needs --data and --rows")
            unknown = sorted(set(a.scenarios) - set(_check_benchmark(a.benchmark)["scenes"]))
            if unknown:
                p.error(f"--scenarios: {unknown} are not scenarios of {a.benchmark}")
            try:
                rows = json.loads(a.rows.read_text())
            except (OSError, json.JSONDecodeError) as e:
                p.error(f"--rows: {a.rows}: not a readable JSON file of rows ({e})")
            if a.list:
                for name, _, _, run in pending_adoptions(a.benchmark, a.runs, a.data, rows, a.scenarios, a.seeds):
                    print(f"{run} <- {name}")
            else:
                adopt_bundled(a.benchmark, a.runs, a.data, rows, a.scenarios, a.seeds, a.device)
    except ValueError as e:
        p.error(str(e))


if __name__ == "__main__":
    main()
