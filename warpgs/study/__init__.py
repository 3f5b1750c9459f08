"""The study (``python -m warpgs.study``): the paper's ablation rows and the GS-Dynamics* comparison, trained over
seeds (runner) and reported as tables and plots (report)."""

from .report import learning_curves_plot, study_report
from .runner import ABLATION_ROWS, RESULT_ROWS, ROW_SETS, SCALES, finished_runs, run_study, scaling_rows

__all__ = ["ABLATION_ROWS", "RESULT_ROWS", "ROW_SETS", "SCALES", "finished_runs", "learning_curves_plot", "run_study",
           "scaling_rows", "study_report"]
