"""The study's report: per scenario a markdown table of mean +- std over seeds (bold: the best row or not
significantly worse, Welch's t-test) and its plots."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from ..train.curves import read_learning_curve
from ..utils.atomic import atomic_write
from .runner import scaling_rows

__all__ = ["learning_curves_plot", "study_report"]


METRICS = (("PSNR", True), ("SSIM", True), ("CD", False), ("delta_avg", True), ("outcome_accuracy", True))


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
        # A diverged rollout is scored on its held frames: its CD (metres off) is in the mean above.
        for name, evals in rows.items():
            diverged = [len(e[trained].get("diverged") or {}) for e in evals]
            if any(diverged):
                lines += [f"{name}: {sum(d > 0 for d in diverged)} of {len(evals)} seeds diverged on some test scenes "
                          f"({', '.join(str(d) for d in diverged)} scenes a seed); their scores are in the mean above.",
                          ""]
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
            if not (Path(folder) / "metrics.jsonl").is_file():
                continue
            losses, validation, run_references = read_learning_curve(folder)
            label = name if j == 0 else None
            axes[0].plot([e + 1 for e in losses], list(losses.values()), color=f"C{i}", marker=".", label=label)
            validation = [r for r in validation if scenario in r["scenarios"]]
            for ax, key in ((axes[1], "CD"), (axes[2], "delta_avg")):
                ax.plot([r["epoch"] + 1 for r in validation], [r["scenarios"][scenario][key] for r in validation],
                        color=f"C{i}", marker=".", label=label)
            references = references or run_references.get(scenario, {})
            drawn = drawn or bool(losses)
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
