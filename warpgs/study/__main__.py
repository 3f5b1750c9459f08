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
import json
from pathlib import Path

from ..train import TrainConfig
from ..utils.atomic import atomic_write
from ..utils.cli import add_debug_flag, one_line_errors
from ..utils.typed_config import merge, parse_override
from .report import _scaling_plot, learning_curves_plot, study_report
from .runner import ROW_SETS, SCALES, finished_runs, run_folder, run_study, scaling_rows

__all__ = ["main"]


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
    add_debug_flag(p)
    a = p.parse_args(argv)
    with one_line_errors(p, a.debug):
        _study(a)


def _study(a) -> None:
    if a.scaling:
        rows = scaling_rows(a.scaling)
    elif a.rows in ROW_SETS:
        rows = ROW_SETS[a.rows]
    else:
        try:
            rows = json.loads(Path(a.rows).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"--rows: {a.rows!r} is neither a row set ({', '.join(ROW_SETS)}) nor a readable "
                             f"JSON file ({e})") from e
    base = dict(SCALES[a.scale])
    for pair in a.set:
        base = merge(base, parse_override(TrainConfig, pair))
    if a.report:
        results = finished_runs(rows, a.scenarios, a.seeds, a.runs)
        if not results:
            raise ValueError(f"--report: no finished run under {a.runs}")
    else:
        results = run_study(rows, base, a.scenarios, a.seeds, a.runs, a.data, parallel=a.parallel,
                            stop_after_minutes=a.stop_after_minutes)
        if sum(len(evals) for per_row in results.values() for evals in per_row.values()) < \
                len(a.scenarios) * len(rows) * len(a.seeds):
            print("the report is written once every run has finished (or pass --report)")
            return
    if a.scaling:
        _scaling_plot(a.out / "scaling.png", results, a.scaling)
    report = study_report(results, a.out, f"warpgs study ({a.scale} scale, seeds {a.seeds})", len(a.seeds))
    for scenario in a.scenarios:
        folders = {name: [run_folder(a.runs, scenario, name, seed) for seed in a.seeds] for name in rows}
        if learning_curves_plot(a.out / f"{scenario}_learning_curves.png", folders, scenario) is not None:
            report += f"\n\n![{scenario}: learning curves]({scenario}_learning_curves.png)"
    report += "\n\nBase configuration of every row:\n\n```json\n" + json.dumps(base, indent=1) + "\n```\n"
    a.out.mkdir(parents=True, exist_ok=True)
    with atomic_write(a.out / "README.md") as tmp:
        tmp.write_text(report)
    print(report)


if __name__ == "__main__":
    main()
