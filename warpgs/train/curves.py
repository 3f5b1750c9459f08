"""learning_curve.png of a run folder, drawn from its metrics.jsonl."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..formats.metrics_log import read_records
from ..utils.atomic import atomic_write

__all__ = ["plot_learning_curve", "read_learning_curve"]


def read_learning_curve(run_dir: Path) -> tuple[dict[int, float], list[dict], dict]:
    """From a run folder's metrics.jsonl: the mean train loss of each epoch (0-based), the validation records
    and the reference predictors' validation scores ({scenario: {predictor: metrics}}, {} if none)."""
    records = read_records(Path(run_dir) / "metrics.jsonl")
    losses: dict[int, list] = {}
    for r in records:
        if r.get("loss") is not None and "event" not in r:
            losses.setdefault(r["epoch"], []).append(r["loss"])
    validation = [r for r in records if r.get("event") == "validation"]
    references = next((r["references"] for r in records if r.get("event") == "reference_validation"), {})
    return {e: float(np.mean(losses[e])) for e in sorted(losses)}, validation, references


def plot_learning_curve(run_dir: Path) -> Path | None:
    """learning_curve.png from metrics.jsonl: train loss per epoch, validation CD and delta_avg per epoch
    per scenario (ringed in red where the model diverged on a held-back scene), the reference predictors as
    horizontal lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    losses, validation, references = read_learning_curve(run_dir)
    if not losses:
        return None
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    axes[0].plot([e + 1 for e in losses], list(losses.values()), marker="o")
    axes[0].set(xlabel="epoch", ylabel="train loss (epoch mean)", yscale="log")
    for ax, key, label in ((axes[1], "CD", "validation CD [cm] ↓"), (axes[2], "delta_avg", "validation δ_avg [%] ↑")):
        for i, scenario in enumerate(sorted({s for r in validation for s in r["scenarios"]})):
            colour = f"C{i}"
            rows = [r for r in validation if scenario in r["scenarios"]]
            xs, ys = [r["epoch"] + 1 for r in rows], [r["scenarios"][scenario][key] for r in rows]
            ax.plot(xs, ys, marker="o", color=colour, label=f"{scenario}: warpgs")
            # An epoch whose model diverged on a held-back scene scores as the model left it: ringed.
            ringed = [(x, y) for x, y, r in zip(xs, ys, rows) if r["scenarios"][scenario].get("diverged")]
            if ringed:
                ax.scatter(*zip(*ringed), s=120, facecolors="none", edgecolors="red", zorder=3,
                           label=f"{scenario}: diverged on a scene")
            for j, (name, m) in enumerate(references.get(scenario, {}).items()):
                ax.axhline(m[key], color=colour, linestyle=("--", ":", "-.")[j % 3], linewidth=1,
                           label=f"{scenario}: {name}")
        ax.set(xlabel="epoch", ylabel=label)
    axes[2].legend(fontsize=6, loc="best")
    fig.tight_layout()
    path = run_dir / "learning_curve.png"
    with atomic_write(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return path
