"""``python -m warpgs.eval``: the command; its help text is :mod:`warpgs.eval.evaluate`'s docstring."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..baselines import REFERENCE_PREDICTORS
from ..data import cross_dataset_root
from ..model import DynamicsModel, bundled_checkpoints, resolve_checkpoint
from ..utils.atomic import atomic_write
from ..utils.cli import add_debug_flag, one_line_errors
from ..utils.distributed import resolve_device
from . import evaluate
from .evaluate import (
    check_references,
    checkpoint_scenarios,
    evaluate_checkpoint,
    evaluate_run,
    evaluation_split,
    read_run_config,
    summarize_runs,
)
from .motion import speed_change_table, speed_changes

__all__ = ["main"]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m warpgs.eval", description=evaluate.__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--run", type=Path, action="append",
                       help="a run folder written by python -m warpgs.train; repeat for mean +- std over runs (seeds)")
    which.add_argument("--checkpoint", help=f"a bundled model ({', '.join(bundled_checkpoints())}) or a model.pt file; "
                                            f"needs --data; writes into --out-dir")
    p.add_argument("--data", type=Path, default=None, help="dataset root (default: the run's)")
    p.add_argument("--cross", action="store_true",
                   help="evaluate on the embedded cross-simulator test split (built if missing) instead; a run's "
                        "report goes into RUN/cross/")
    p.add_argument("--scenario", action="append", default=None,
                   help="with --checkpoint, or --run with --speed-change: the scenarios to evaluate on (default: "
                        "the model's own)")
    p.add_argument("--out-dir", type=Path, default=Path("runs") / "eval",
                   help="with --checkpoint: where eval.md, eval.json, plots/ and videos/ go")
    p.add_argument("--device", default="auto", help="auto (CUDA if available), cpu or cuda[:N]")
    p.add_argument("--out", type=Path, default=None, help="also write the (summary) report to this markdown file")
    p.add_argument("--reuse", action="store_true", help="use a run's existing eval.json instead of evaluating again")
    p.add_argument("--no-videos", action="store_true", help="write no videos (the metrics and plots only)")
    p.add_argument("--metrics-only", action="store_true",
                   help="render nothing: CD, δ_avg and the outcomes only (no PSNR / SSIM, no videos), into "
                        "eval_metrics.md / .json beside a full evaluation's eval.md / .json")
    p.add_argument("--speed-change", action="store_true",
                   help="instead of the rollouts: how the model changes each moving object's speed in one step "
                        "against the pseudo labels, by contact slip (does it tell a rolling ball from a sliding "
                        "pin?), on the test split of each scenario")
    p.add_argument("--references", default="all", metavar="NAMES",
                   help=f"reference predictors beside the model: all, none or a comma-separated list of "
                        f"{', '.join(REFERENCE_PREDICTORS)}")
    add_debug_flag(p)
    a = p.parse_args(argv)
    with one_line_errors(p, a.debug):
        report = _evaluate(p, a)
        print(report)
        if a.out is not None:
            with atomic_write(a.out) as tmp:
                tmp.write_text(report + "\n")


def _references(value: str) -> tuple[str, ...]:
    if value in ("all", "none"):
        return check_references(value == "all")
    return check_references(name.strip() for name in value.split(",") if name.strip())


def _evaluate(p: argparse.ArgumentParser, a: argparse.Namespace) -> str:
    device = resolve_device(a.device)
    if a.speed_change:
        given = [flag for flag, on in (("--reuse", a.reuse), ("--metrics-only", a.metrics_only),
                                       ("--no-videos", a.no_videos), ("--references", a.references != "all"))
                 if on]
        if given:
            p.error(f"--speed-change renders nothing and compares no references: {', '.join(given)} "
                    f"do not apply to it")
    elif a.run is not None and a.scenario:
        p.error("--scenario: with --run only for --speed-change (a run is evaluated on its own scenarios)")
    options = dict(videos=not a.no_videos, images=not a.metrics_only, references=_references(a.references))
    split = None
    if a.cross:
        if a.data is not None:
            p.error("--cross is a dataset of its own: pass --cross or --data, not both")
        a.data, split = cross_dataset_root(), "cross-simulator split"
    if a.checkpoint is not None and a.data is None:
        p.error("--checkpoint needs --data (a dataset root in the scene layout)")
    if a.speed_change:
        return _speed_change(a, device, split or "test split")
    if a.checkpoint is not None:
        return evaluate_checkpoint(a.checkpoint, a.data, a.out_dir, a.scenario, device=device, split=split, **options)
    reports = []
    if a.metrics_only and (a.reuse or len(a.run) > 1):
        raise ValueError("--metrics-only: evaluates one run afresh (the summaries over runs and --reuse read "
                         "full evaluations)")
    for run in a.run:
        if a.reuse and (run / ("cross" if a.cross else "") / "eval.json").is_file():  # evaluated before
            continue
        _check_run_folder(run)
        reports.append(evaluate_run(run, a.data, device=device, out_dir=run / "cross" if a.cross else None,
                                    split=split, **options))
    folder = "cross" if a.cross else ""
    if len(a.run) > 1:
        return summarize_runs(a.run, folder)
    return reports[0] if reports else (a.run[0] / folder / "eval.md").read_text()


def _check_run_folder(run: Path) -> None:
    if not (run / "config.json").is_file() or not (run / "model.pt").is_file():
        raise ValueError(f"--run: {run} is not a finished run folder (it needs config.json and model.pt)")


def _speed_change(a: argparse.Namespace, device, split: str) -> str:
    if a.checkpoint is not None:
        path, info = resolve_checkpoint(a.checkpoint)
        models = [(str(path), path, checkpoint_scenarios(info, a.scenario), info.get("id_mode", "vote"), a.data)]
    else:
        models = []
        for run in a.run:
            _check_run_folder(run)
            config = read_run_config(run)
            models.append((str(run), run / "model.pt", a.scenario or config["scenarios"], config["id_mode"],
                           a.data or Path(config["data"])))
    text = []
    for name, path, scenarios, id_mode, root in models:
        model = DynamicsModel.load(path)
        for scenario in scenarios:
            rows = speed_changes(model, evaluation_split(root, scenario, id_mode), device, progress=True)
            text += [f"## {name}: {scenario}, one-step speed change on {root} ({split}) [cm / frame]", "",
                     speed_change_table(rows), ""]
    return "\n".join(text)


if __name__ == "__main__":
    main()
