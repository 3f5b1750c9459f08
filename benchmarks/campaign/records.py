"""The campaign's finished runs outlive the machine that trained them: their records are kept in the
repository, and the bundled models count as finished runs.

    python benchmarks/campaign/records.py keep --benchmark paper-320-varied --runs RUNS
    python benchmarks/campaign/records.py restore --benchmark paper-320-varied --runs RUNS --data DATA \
        --rows ROWS.json --scenarios bowling --device cuda

``keep`` copies each finished run's config.json, eval.json and metrics.jsonl (no checkpoint) from RUNS to
benchmarks/campaign/finished/<benchmark>/, the same relative folders. ``restore`` puts them back into
RUNS where a run is not finished there, and evaluates every bundled model of the campaign whose run is
still missing: one that trained on the benchmark's data spec, on one scenario, with the architecture of
exactly one row, at a seed. Its run folder gets the model's training config and, evaluated on DATA's test
split, eval.json, which ``warpgs.study`` reads as a finished run: a fresh machine evaluates it in a minute
instead of training it again. The rows' learning curves need metrics.jsonl, which an adopted model lacks.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from warpgs.data.generate import BENCHMARKS
from warpgs.eval.evaluate import evaluate_checkpoint
from warpgs.model import bundled_checkpoints, resolve_checkpoint
from warpgs.study.runner import run_folder
from warpgs.utils.atomic import atomic_write

FINISHED = Path(__file__).resolve().parent / "finished"
RECORDS = ("config.json", "eval.json", "metrics.jsonl")


def _spec_name(benchmark: str) -> str:
    if benchmark not in BENCHMARKS:
        raise ValueError(f"--benchmark: expected one of {sorted(BENCHMARKS)}, got {benchmark!r}")
    return BENCHMARKS[benchmark]["name"]


def keep(benchmark: str, runs: Path, finished: Path = FINISHED) -> list[Path]:
    """Copy the records of every finished run under ``runs`` into ``finished/<benchmark>``."""
    _spec_name(benchmark)
    kept = []
    for evaluation in sorted(Path(runs).glob("*/*/seed*/eval.json")):
        run = evaluation.parent
        target = finished / benchmark / run.relative_to(runs)
        target.mkdir(parents=True, exist_ok=True)
        for name in RECORDS:
            if (run / name).is_file():
                with atomic_write(target / name) as tmp:
                    shutil.copyfile(run / name, tmp)
        kept.append(target)
    return kept


def restore(benchmark: str, runs: Path, finished: Path = FINISHED) -> list[Path]:
    """Put the kept records back into ``runs`` where a run is not finished there."""
    _spec_name(benchmark)
    restored = []
    for evaluation in sorted((finished / benchmark).glob("*/*/seed*/eval.json")):
        kept = evaluation.parent
        run = Path(runs) / kept.relative_to(finished / benchmark)
        if (run / "eval.json").is_file():
            continue
        if run.exists():  # a run begun here again: the kept record is the finished one
            shutil.rmtree(run)
        shutil.copytree(kept, run)
        restored.append(run)
    return restored


def campaign_models(benchmark: str, rows: dict, scenarios: list[str]) -> list[tuple[str, str, str, int]]:
    """(bundled name, scenario, row, seed) of every bundled model that is a run of this campaign."""
    spec = _spec_name(benchmark)
    architectures: dict[str, list[str]] = {}
    for row, overrides in rows.items():
        architectures.setdefault(overrides.get("model", {}).get("architecture", "warpgs"), []).append(row)
    found = []
    for name in bundled_checkpoints():
        _, info = resolve_checkpoint(name)
        config = info.get("train_config", {})
        scenario = info.get("scenarios", [None])
        matching = architectures.get(config.get("model", {}).get("architecture", "warpgs"), [])
        if (info.get("data", {}).get("spec") == spec and len(scenario) == 1 and scenario[0] in scenarios
                and len(matching) == 1 and isinstance(config.get("seed"), int)):
            found.append((name, scenario[0], matching[0], config["seed"]))
    return found


def adopt_bundled(benchmark: str, runs: Path, data: Path, rows: dict, scenarios: list[str],
                  device: str = "cpu") -> list[Path]:
    """Evaluate the campaign's bundled models whose run folders under ``runs`` are not finished."""
    adopted = []
    for name, scenario, row, seed in campaign_models(benchmark, rows, scenarios):
        run = run_folder(runs, scenario, row, seed)
        if (run / "eval.json").is_file():
            continue
        if run.exists():  # begun here again: the bundled model is the finished run
            shutil.rmtree(run)
        run.mkdir(parents=True)
        _, info = resolve_checkpoint(name)
        with atomic_write(run / "config.json") as tmp:
            tmp.write_text(json.dumps(info["train_config"], indent=1) + "\n")
        evaluate_checkpoint(name, data, run, [scenario], progress=False, device=device, videos=False)
        adopted.append(run)
    return adopted


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("action", choices=("keep", "restore"))
    p.add_argument("--benchmark", required=True, help=f"a name of {sorted(BENCHMARKS)}")
    p.add_argument("--runs", type=Path, required=True, help="the campaign's run folders")
    p.add_argument("--data", type=Path, help="restore: the benchmark's data root (its test split evaluates "
                                             "the bundled models)")
    p.add_argument("--rows", type=Path, help="restore: the rows JSON the study trains")
    p.add_argument("--scenarios", nargs="+", default=["bowling", "cube_stacks"])
    p.add_argument("--device", default="cpu")
    a = p.parse_args(argv)
    try:
        if a.action == "keep":
            for run in keep(a.benchmark, a.runs):
                print(f"kept {run}")
            return
        if a.data is None or a.rows is None:
            p.error("restore needs --data and --rows")
        for run in restore(a.benchmark, a.runs):
            print(f"restored {run} (finished on an earlier machine)")
        for run in adopt_bundled(a.benchmark, a.runs, a.data, json.loads(a.rows.read_text()), a.scenarios, a.device):
            print(f"adopted {run}: a bundled model, evaluated on {a.data}")
    except ValueError as e:
        p.error(str(e))


if __name__ == "__main__":
    main()
