"""The study (``python -m warpgs.study``); the code is in runner.py, split by the next commit."""

from .runner import (
    ABLATION_ROWS,
    RESULT_ROWS,
    ROW_SETS,
    SCALES,
    finished_runs,
    learning_curves_plot,
    run_study,
    scaling_rows,
    study_report,
)

__all__ = ["ABLATION_ROWS", "RESULT_ROWS", "ROW_SETS", "SCALES", "finished_runs", "learning_curves_plot", "run_study",
           "scaling_rows", "study_report"]
