"""``python -m warpgs.eval``: the command; its help text is :mod:`warpgs.eval.evaluate`'s docstring."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..model import bundled_checkpoints
from ..utils.atomic import atomic_write
from ..utils.distributed import resolve_device
from . import evaluate
from .evaluate import evaluate_checkpoint, evaluate_run, summarize_runs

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
    p.add_argument("--scenario", action="append", default=None,
                   help="with --checkpoint: the scenarios to evaluate on (default: the model's own)")
    p.add_argument("--out-dir", type=Path, default=Path("runs") / "eval",
                   help="with --checkpoint: where eval.md, eval.json, plots/ and videos/ go")
    p.add_argument("--device", default="auto", help="auto (CUDA if available), cpu or cuda[:N]")
    p.add_argument("--out", type=Path, default=None, help="also write the (summary) report to this markdown file")
    p.add_argument("--reuse", action="store_true", help="use a run's existing eval.json instead of evaluating again")
    a = p.parse_args(argv)
    device = resolve_device(a.device)
    if a.checkpoint is not None:
        if a.data is None:
            p.error("--checkpoint needs --data (a dataset root in the scene layout)")
        try:
            report = evaluate_checkpoint(a.checkpoint, a.data, a.out_dir, a.scenario, device=device)
        except ValueError as e:
            p.exit(2, f"{p.prog}: error: {e}\n")
        print(report)
        return
    reports = []
    try:
        for run in a.run:
            if a.reuse and (run / "eval.json").is_file():
                continue
            if not (run / "config.json").is_file() or not (run / "model.pt").is_file():
                raise ValueError(f"--run: {run} is not a finished run folder (it needs config.json and model.pt)")
            reports.append(evaluate_run(run, a.data, device=device))
        if len(a.run) > 1:
            report = summarize_runs(a.run)
        else:
            report = reports[0] if reports else (a.run[0] / "eval.md").read_text()
    except (ValueError, OSError) as e:  # a bad run folder or data root: one line, not a traceback
        p.exit(2, f"{p.prog}: error: {e}\n")
    print(report)
    if a.out is not None:
        with atomic_write(a.out) as tmp:
            tmp.write_text(report + "\n")


if __name__ == "__main__":
    main()
