"""python -m warpgs.study: the paper's ablation table and the GS-Dynamics* comparison, over seeds.

Every row of the study is a set of TrainConfig overrides on a common base; each
(scenario, row, seed) is trained into its own run folder and evaluated on that
scenario's test split. Finished runs (eval.json present) are skipped and
interrupted ones resume from their checkpoint, so the study itself can be killed
and restarted. The report (markdown + plots) gives mean +- std over seeds per
metric; a cell is bold where its row is the best or not significantly worse than
the best (one-sided unpaired Welch t-test, p < 0.05, over seeds), as the paper marks
its tables. Reference predictors (constant velocity, stay still, ...) are in every
table.

    python -m warpgs.study                                  # CPU-sized: the default data, 3 seeds
    python -m warpgs.study --scale paper --data /data/gs_physics --runs runs/study-paper --out docs/study-paper
    python -m warpgs.study --rows results --scale paper --data D --parallel 4 --stop-after-minutes 8   # in parts
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import multiprocessing as mp
import time
import warnings
from pathlib import Path

import numpy as np

from ..eval import evaluate_run
from ..train import PRESETS, TrainConfig, train
from ..utils.atomic import atomic_write
from ..utils.checks import check_int
from ..utils.distributed import resolve_device
from ..utils.typed_config import build, merge, parse_override

__all__ = ["ABLATION_ROWS", "RESULT_ROWS", "ROW_SETS", "SCALES", "finished_runs", "learning_curves_plot", "run_study",
           "scaling_rows", "study_report"]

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

METRICS = (("PSNR", True), ("SSIM", True), ("CD", False), ("delta_avg", True), ("outcome_accuracy", True))


def _row_config(base: dict, row: dict, scenario: str, seed: int, data: str | None) -> TrainConfig:
    over = {k: v for k, v in row.items() if k not in ("bowling", "cube_stacks")}
    values = merge(merge(base, over), row.get(scenario, {}))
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
            evaluate_run(run, progress=False, device=resolve_device(cfg.device), videos=False, references=references)


def run_study(rows: dict[str, dict], base: dict, scenarios: list[str], seeds: list[int], runs: Path,
              data: str | None = None, progress: bool = True, parallel: int = 1,
              stop_after_minutes: float | None = None) -> dict:
    """Train and evaluate every (scenario, row, seed) not finished yet; returns {scenario: {row: [eval, ...]}}
    of the finished runs (all of them unless the time budget ran out first).

    ``parallel``: runs trained at once, each in a process of its own (its output in ``<run>/train.log``);
    runs of small batches can share one GPU (docs/results.md has the measured throughput). ``stop_after_minutes``:
    the budget of this call; runs still training when it ends checkpoint and stop, runs not started wait,
    and calling again with the same arguments goes on from there.
    """
    parallel = check_int("parallel", parallel)
    if stop_after_minutes is not None and not stop_after_minutes > 0:
        raise ValueError(f"stop_after_minutes: expected a number of minutes > 0, got {stop_after_minutes!r}")
    deadline = None if stop_after_minutes is None else time.monotonic() + 60.0 * stop_after_minutes
    jobs = [(scenario, name, seed, runs / scenario / _slug(name) / f"seed{seed}")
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
                path = Path(runs) / scenario / _slug(name) / f"seed{seed}" / "eval.json"
                if path.is_file():
                    results.setdefault(scenario, {}).setdefault(name, []).append(
                        json.loads(path.read_text())[scenario])
    return results


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name.lower()).strip("_")


def _welch_worse(best: np.ndarray, other: np.ndarray, higher_is_better: bool) -> bool:
    """Is ``other`` significantly worse than ``best`` (one-sided test, p < 0.05)?

    Welch's unpaired t-test over seeds; a deterministic row (one value, e.g. a reference predictor)
    is a constant, tested against the other row's seeds with a one-sample t-test; two constants
    differ whenever their values do.
    """
    from scipy import stats

    better = "greater" if higher_is_better else "less"
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # nearly identical seeds: scipy warns, p is still usable
        if len(best) >= 2 and len(other) >= 2:
            p = stats.ttest_ind(best, other, equal_var=False, alternative=better).pvalue
        elif len(best) >= 2 and len(other) == 1:
            p = stats.ttest_1samp(best, other[0], alternative=better).pvalue
        elif len(best) == 1 and len(other) >= 2:
            p = stats.ttest_1samp(other, best[0], alternative="less" if higher_is_better else "greater").pvalue
        else:
            return bool(best[0] != other[0])
    return bool(np.isfinite(p) and p < 0.05)


def study_report(results: dict, out: Path, title: str, seeds: int | None = None) -> str:
    """Markdown tables (mean +- std over seeds, bold: best or not significantly worse) and plots under ``out``.
    ``seeds``: the seeds each row was meant to have (default: the most any row has); a row with fewer says so."""
    lines = [f"# {title}", ""]
    for scenario, rows in results.items():
        table: dict[str, dict[str, np.ndarray]] = {}
        trained = "warpgs (trained)"  # each run's own model in its eval.json
        for name, evals in rows.items():
            table[name] = {k: np.array([e[trained][k] for e in evals if e[trained].get(k) is not None])
                           for k, _ in METRICS}
        # The reference predictors: in the evaluation of one run a scenario (the first that holds them).
        first = next((e for evals in rows.values() for e in evals if len(e) > 1), next(iter(rows.values()))[0])
        for ref in (n for n in first if n != trained):
            table[ref] = {k: np.array([first[ref][k]]) if first[ref].get(k) is not None else np.array([])
                          for k, _ in METRICS}
        meant = seeds or max(len(v) for v in rows.values())
        lines += [f"## {scenario} (mean ± std over {meant} seeds; reference predictors are deterministic)", "",
                  "| Method | PSNR ↑ | SSIM ↑ | CD [cm] ↓ | δ_avg [%] ↑ | outcome accuracy [%] ↑ |",
                  "|---|---|---|---|---|---|"]
        bold = {}
        for key, higher in METRICS:
            filled = {n: v[key] for n, v in table.items() if len(v[key])}
            if not filled:
                continue
            best = (max if higher else min)(filled, key=lambda n: filled[n].mean())
            for n, values in filled.items():
                bold[(n, key)] = n == best or not _welch_worse(filled[best], values, higher)
        for name, values in table.items():
            label = name if name not in rows or len(rows[name]) == meant else \
                f"{name} ({len(rows[name])} seed{'s' if len(rows[name]) > 1 else ''})"
            cells = []
            for key, _ in METRICS:
                v = values[key] * (100 if key == "outcome_accuracy" else 1)
                if not len(v):
                    cells.append("n/a")
                    continue
                digits = 3 if key == "SSIM" else 2
                text = f"{v.mean():.{digits}f} ± {v.std(ddof=1) if len(v) > 1 else 0.0:.{digits}f}"
                cells.append(f"**{text}**" if bold.get((name, key)) else text)
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines.append("")
        _bar_plot(out / f"{scenario}_cd_delta.png", table, scenario)
        lines += [f"![{scenario}]({scenario}_cd_delta.png)", ""]
    lines.append("LPIPS: n/a (its backbone weights are not available offline).")
    return "\n".join(lines)


def _bar_plot(path: Path, table: dict, scenario: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(table)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, (key, label) in zip(axes, [("CD", "CD [cm] ↓"), ("delta_avg", "δ_avg [%] ↑")]):
        means = [table[n][key].mean() if len(table[n][key]) else 0 for n in names]
        stds = [table[n][key].std(ddof=1) if len(table[n][key]) > 1 else 0 for n in names]
        ax.barh(range(len(names)), means, xerr=stds, color="tab:blue")
        ax.set_yticks(range(len(names)), names, fontsize=7)
        ax.invert_yaxis()
        ax.set_xlabel(label)
    fig.suptitle(scenario)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def learning_curves_plot(path: Path, runs: dict[str, list[Path]], scenario: str) -> Path | None:
    """Train loss and validation CD / delta_avg per epoch of every run (``{row: [run folder, ...]}``) of one
    scenario, one colour a row, one line a seed; the reference predictors' validation scores dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    references: dict = {}
    drawn = False
    for i, (name, folders) in enumerate(runs.items()):
        for j, folder in enumerate(folders):
            log = Path(folder) / "metrics.jsonl"
            if not log.is_file():
                continue
            records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
            losses: dict[int, list] = {}
            for r in records:
                if r.get("loss") is not None and "event" not in r:
                    losses.setdefault(r["epoch"], []).append(r["loss"])
            label = name if j == 0 else None
            epochs = sorted(losses)
            axes[0].plot([e + 1 for e in epochs], [float(np.mean(losses[e])) for e in epochs], color=f"C{i}",
                         marker=".", label=label)
            validation = [r for r in records if r.get("event") == "validation" and scenario in r["scenarios"]]
            for ax, key in ((axes[1], "CD"), (axes[2], "delta_avg")):
                ax.plot([r["epoch"] + 1 for r in validation], [r["scenarios"][scenario][key] for r in validation],
                        color=f"C{i}", marker=".", label=label)
            references = references or next((r["references"].get(scenario, {}) for r in records
                                             if r.get("event") == "reference_validation"), {})
            drawn = drawn or bool(epochs)
    if not drawn:
        plt.close(fig)
        return None
    for ax, key in ((axes[1], "CD"), (axes[2], "delta_avg")):
        for j, (name, m) in enumerate(references.items()):
            ax.axhline(m[key], color="grey", linestyle=("--", ":", "-.")[j % 3], linewidth=1, label=name)
    axes[0].set(xlabel="epoch", ylabel="train loss (epoch mean)", yscale="log")
    axes[1].set(xlabel="epoch", ylabel="validation CD [cm] ↓")
    axes[2].set(xlabel="epoch", ylabel="validation δ_avg [%] ↑")
    axes[2].legend(fontsize=6, loc="best")
    fig.suptitle(scenario)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return path


def _scaling_plot(path: Path, results: dict, counts: list[int]) -> None:
    """Test CD and delta_avg (mean +- std over seeds) against the number of training scenes, per scenario."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, (key, label) in zip(axes, [("CD", "test CD [cm] ↓"), ("delta_avg", "test δ_avg [%] ↑")]):
        for scenario, rows in results.items():
            values = [np.array([e["warpgs (trained)"][key] for e in rows[name]]) for name in scaling_rows(counts)]
            ax.errorbar(counts, [v.mean() for v in values], yerr=[v.std(ddof=1) if len(v) > 1 else 0 for v in values],
                        marker="o", capsize=3, label=scenario)
        ax.set(xscale="log", xlabel="training scenes", ylabel=label)
        ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m warpgs.study", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scale", choices=sorted(SCALES), default="cpu", help="training base of every row")
    p.add_argument("--rows", default="ablation",
                   help=f"a row set ({', '.join(ROW_SETS)}) or a JSON file {{name: TrainConfig overrides}}")
    p.add_argument("--scaling", type=int, nargs="+", default=None, metavar="N",
                   help="instead of --rows: the scaling curve, one row per number of training scenes")
    p.add_argument("--data", default=None, help="dataset root (default: the embedded default dataset)")
    p.add_argument("--scenarios", nargs="+", default=["bowling", "cube_stacks"])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a base TrainConfig field")
    p.add_argument("--runs", type=Path, default=Path("runs") / "study", help="one run folder per (scenario, row, seed)")
    p.add_argument("--out", type=Path, default=Path("docs") / "study", help="report folder (README.md + plots)")
    p.add_argument("--parallel", type=int, default=1, metavar="N",
                   help="train N runs at once, each in its own process (its output in <run>/train.log)")
    p.add_argument("--stop-after-minutes", type=float, default=None, metavar="M",
                   help="budget of this call: running runs checkpoint and stop, the rest wait; rerun to go on")
    p.add_argument("--report", action="store_true",
                   help="train nothing: report the finished runs under --runs (rows may have fewer seeds)")
    a = p.parse_args(argv)
    if a.scaling:
        rows = scaling_rows(a.scaling)
    elif a.rows in ROW_SETS:
        rows = ROW_SETS[a.rows]
    else:
        try:
            rows = json.loads(Path(a.rows).read_text())
        except (OSError, json.JSONDecodeError) as e:
            p.error(f"--rows: {a.rows!r} is neither a row set ({', '.join(ROW_SETS)}) nor a readable JSON file ({e})")
    base = dict(SCALES[a.scale])
    try:
        for pair in a.set:
            base = merge(base, parse_override(TrainConfig, pair))
    except ValueError as e:
        p.error(str(e))
    if a.report:
        results = finished_runs(rows, a.scenarios, a.seeds, a.runs)
        if not results:
            p.exit(2, f"{p.prog}: error: --report: no finished run under {a.runs}\n")
    else:
        try:
            results = run_study(rows, base, a.scenarios, a.seeds, a.runs, a.data, parallel=a.parallel,
                                stop_after_minutes=a.stop_after_minutes)
        except ValueError as e:
            p.exit(2, f"{p.prog}: error: {e}\n")
        if sum(len(evals) for per_row in results.values() for evals in per_row.values()) < \
                len(a.scenarios) * len(rows) * len(a.seeds):
            print("the report is written once every run has finished (or pass --report)")
            return
    if a.scaling:
        _scaling_plot(a.out / "scaling.png", results, a.scaling)
    report = study_report(results, a.out, f"warpgs study ({a.scale} scale, seeds {a.seeds})", len(a.seeds))
    for scenario in a.scenarios:
        folders = {name: [a.runs / scenario / _slug(name) / f"seed{seed}" for seed in a.seeds] for name in rows}
        if learning_curves_plot(a.out / f"{scenario}_learning_curves.png", folders, scenario) is not None:
            report += f"\n\n![{scenario}: learning curves]({scenario}_learning_curves.png)"
    report += "\n\nBase configuration of every row:\n\n```json\n" + json.dumps(base, indent=1) + "\n```\n"
    a.out.mkdir(parents=True, exist_ok=True)
    with atomic_write(a.out / "README.md") as tmp:
        tmp.write_text(report)
    print(report)


if __name__ == "__main__":
    main()
