"""The study runner: rows x seeds trained and evaluated once, t-test bolding, the report."""

import dataclasses
import json

import numpy as np
import pytest
from test_train import tiny_root  # noqa: F401  (the module-scoped dataset fixture)

from warpgs.study import run_study, study_report
from warpgs.study.__main__ import main
from warpgs.study.report import _welch_worse
from warpgs.study.runner import _row_config, _train_and_evaluate
from warpgs.train import TrainConfig


def test_welch_test_marks_only_clear_differences():
    best = np.array([10.0, 10.2, 9.9])
    assert _welch_worse(best, np.array([6.0, 6.3, 5.8]), higher_is_better=True)
    assert not _welch_worse(best, np.array([14.0, 14.3, 13.8]), higher_is_better=True)
    assert not _welch_worse(best, np.array([10.1, 9.8, 10.3]), higher_is_better=True)
    assert _welch_worse(np.array([1.0, 1.1, 0.9]), np.array([3.0, 3.2, 2.9]), higher_is_better=False)
    # A deterministic row (one value) is a constant: one-sample tests, either way round.
    assert _welch_worse(best, np.array([5.0]), higher_is_better=True)
    assert not _welch_worse(best, np.array([10.05]), higher_is_better=True)
    assert _welch_worse(np.array([20.0]), best, higher_is_better=True)
    assert _welch_worse(np.array([2.0]), np.array([3.0]), higher_is_better=True)


def test_study_trains_each_row_and_seed_once_and_reports(tiny_root, tmp_path):  # noqa: F811
    base = dict(batch_size=2, epochs=1, samples_per_scene=2, hard_example_mining=False, evaluate=False,
                device="cpu", model={"widths": [8, 16, 16], "k": 8})
    rows = {"both losses": {}, "GS-Dynamics*": {"model": {"architecture": "gs_dynamics"},
                                                "bowling": {"model": {"gs_dynamics": {"grid_size": 0.04}}}}}
    runs = tmp_path / "runs"
    results = run_study(rows, base, ["bowling"], [0, 1], runs, data=str(tiny_root), progress=False)
    assert set(results["bowling"]) == set(rows) and all(len(v) == 2 for v in results["bowling"].values())
    config = json.loads((runs / "bowling" / "gs_dynamics" / "seed1" / "config.json").read_text())
    assert config["model"]["architecture"] == "gs_dynamics" and config["model"]["gs_dynamics"]["grid_size"] == 0.04
    assert config["seed"] == 1 and config["scenarios"] == ["bowling"]
    stamp = (runs / "bowling" / "both_losses" / "seed0" / "eval.json").stat().st_mtime_ns
    again = run_study(rows, base, ["bowling"], [0, 1], runs, data=str(tiny_root), progress=False)
    assert (runs / "bowling" / "both_losses" / "seed0" / "eval.json").stat().st_mtime_ns == stamp  # skipped
    assert again == results
    report = study_report(results, tmp_path / "out", "tiny study")
    assert "| both losses |" in report and "| GS-Dynamics* |" in report and "| constant velocity |" in report
    assert "**" in report and (tmp_path / "out" / "bowling_cd_delta.png").stat().st_size > 0


def test_scaling_rows_train_on_the_first_n_scenes(tmp_path, tiny_root):  # noqa: F811
    import shutil

    from warpgs.study import scaling_rows
    from warpgs.train.loop import _datasets
    from warpgs.utils.typed_config import build, merge

    root = tmp_path / "data"
    for number in ("00000", "00001", "00002"):
        shutil.copytree(tiny_root / "bowling" / "train" / "scene_00000", root / "bowling" / "train" / f"scene_{number}")
    rows = scaling_rows([1, 2])
    assert list(rows) == ["warpgs, 1 train scenes", "warpgs, 2 train scenes"]
    cfg = build(TrainConfig, merge({"scenarios": ["bowling"], "validation_scenes": 1}, rows["warpgs, 1 train scenes"]))
    (train_set,), (val_set,) = _datasets(root, cfg, verbose=False)
    assert [s.name for s in train_set.scenes] == ["scene_00000"] and [s.name for s in val_set.scenes] == ["scene_00002"]
    with pytest.raises(ValueError, match="train_scenes: .* has 2 training scenes after holding back 1, fewer than 3"):
        _datasets(root, build(TrainConfig, {"scenarios": ["bowling"], "validation_scenes": 1, "train_scenes": 3}),
                  False)


def test_a_parallel_study_matches_one_run_after_another_and_a_budget_stops_and_resumes(tiny_root, tmp_path):  # noqa: F811
    base = dict(batch_size=2, epochs=2, samples_per_scene=4, hard_example_mining=False, evaluate=False,
                device="cpu", model={"widths": [8, 16, 16], "k": 8})
    rows = {"a": {}, "b": {"optimizer": {"lr": 3e-3}}}
    runs = tmp_path / "runs"
    assert run_study(rows, base, ["bowling"], [0], runs, data=str(tiny_root), progress=False, parallel=2,
                     stop_after_minutes=1e-9) == {}  # the budget is spent before any run starts
    assert not runs.exists()
    # One run, stopped by its budget after its first step (mid-epoch), then finished by a second call.
    values = dataclasses.asdict(_row_config(base, rows["b"], "bowling", 0, str(tiny_root)))
    run, log = tmp_path / "job", tmp_path / "job.log"
    _train_and_evaluate(values, str(run), False, 1e-9, str(log), True)
    assert "stopped after" in log.read_text() and not (run / "eval.json").exists()
    _train_and_evaluate(values, str(run), False, None, str(log), True)
    assert (run / "eval.json").is_file()
    results = run_study(rows, base, ["bowling"], [0], runs, data=str(tiny_root), progress=False, parallel=2)
    assert set(results["bowling"]) == {"a", "b"} and (runs / "bowling" / "a" / "seed0" / "train.log").is_file()
    assert "stay still" in results["bowling"]["a"][0] and "stay still" not in results["bowling"]["b"][0]
    # The same runs in one process give the same models; so does the stopped and resumed one.
    alone = run_study(rows, base, ["bowling"], [0], tmp_path / "alone", data=str(tiny_root), progress=False)
    def scores(evaluation: dict) -> dict:  # all but the evaluation's own timing
        return {k: v for k, v in evaluation["warpgs (trained)"].items() if k != "seconds"}

    trained = scores(results["bowling"]["b"][0])
    assert scores(alone["bowling"]["b"][0]) == trained
    assert scores(json.loads((run / "eval.json").read_text())["bowling"]) == trained
    with pytest.raises(ValueError, match="parallel: expected an int >= 1"):
        run_study(rows, base, ["bowling"], [0], runs, data=str(tiny_root), parallel=0)
    # --report: the finished runs' tables and learning curves, a row with fewer seeds labelled so.
    rows_file = tmp_path / "rows.json"
    rows_file.write_text(json.dumps(rows))
    out = tmp_path / "report"
    main(["--rows", str(rows_file), "--seeds", "0", "1", "--scenarios", "bowling", "--runs", str(runs), "--report",
          "--out", str(out)])
    report = (out / "README.md").read_text()
    assert "| a (1 seed) |" in report and "| stay still |" in report
    assert (out / "bowling_learning_curves.png").stat().st_size > 0
    with pytest.raises(SystemExit):
        main(["--rows", str(rows_file), "--runs", str(tmp_path / "none"), "--report", "--out", str(out)])
