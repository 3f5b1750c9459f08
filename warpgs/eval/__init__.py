"""Evaluation: rollouts over a split's test scenes, the paper's metrics and the report (``python -m warpgs.eval``)."""

from .evaluate import (
    EVAL_MIN_GS_FRAMES,
    check_references,
    evaluate_checkpoint,
    evaluate_model,
    evaluate_predictor,
    evaluate_run,
    markdown_table,
    read_run_config,
    summarize_runs,
)
from .motion import speed_change_table, speed_changes

__all__ = ["check_references", "read_run_config", "evaluate_predictor", "evaluate_model", "evaluate_run",
           "evaluate_checkpoint", "markdown_table", "summarize_runs", "EVAL_MIN_GS_FRAMES",
           "speed_changes", "speed_change_table"]
