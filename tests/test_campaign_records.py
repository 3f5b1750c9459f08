"""benchmarks/campaign/records.py: finished campaign runs kept in the repository and bundled models adopted."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import FIXTURE_ROOT

from warpgs.study.runner import finished_runs, run_folder

CAMPAIGN = Path(__file__).resolve().parents[1] / "benchmarks" / "campaign"
sys.path.insert(0, str(CAMPAIGN))
import records  # noqa: E402

ROWS = json.loads((CAMPAIGN / "both.json").read_text())


def finished_run(run: Path, cd: float) -> Path:
    run.mkdir(parents=True)
    (run / "config.json").write_text("{}")
    (run / "eval.json").write_text(json.dumps({"bowling": {"warpgs (trained)": {"CD": cd}}}))
    (run / "metrics.jsonl").write_text('{"step": 1}\n')
    (run / "checkpoint.pt").write_bytes(b"weights")
    return run


def test_kept_records_come_back_where_a_run_is_not_finished(tmp_path):
    trained, finished = tmp_path / "trained", tmp_path / "finished"
    finished_run(run_folder(trained, "bowling", "GS-Dynamics*", 0), 9.8)
    run_folder(trained, "bowling", "warpgs", 1).mkdir(parents=True)  # begun, not finished: not kept
    kept = records.keep("paper-320-varied", trained, finished)
    assert [p.relative_to(finished).as_posix() for p in kept] == ["paper-320-varied/bowling/gs_dynamics/seed0"]
    assert sorted(p.name for p in kept[0].iterdir()) == sorted(records.RECORDS)  # no checkpoint
    (kept[0] / "stale.json").write_text("{}")
    assert records.keep("paper-320-varied", trained, finished) == kept
    assert sorted(p.name for p in kept[0].iterdir()) == sorted(records.RECORDS)  # replaced as a whole

    fresh = tmp_path / "fresh"
    begun = run_folder(fresh, "bowling", "GS-Dynamics*", 0)
    begun.mkdir(parents=True)
    (begun / "checkpoint.pt").write_bytes(b"a run begun again on a new machine")
    assert records.restore("paper-320-varied", fresh, finished) == [begun]
    assert not (begun / "checkpoint.pt").exists()
    results = finished_runs(ROWS, ["bowling"], [0], fresh)
    assert results["bowling"]["GS-Dynamics*"][0]["warpgs (trained)"]["CD"] == 9.8

    (begun / "eval.json").write_text(json.dumps({"bowling": {"warpgs (trained)": {"CD": 1.0}}}))
    assert records.restore("paper-320-varied", fresh, finished) == []  # a run finished here is kept as it is
    assert json.loads((begun / "eval.json").read_text())["bowling"]["warpgs (trained)"]["CD"] == 1.0


def test_an_unknown_benchmark_is_refused(tmp_path):
    with pytest.raises(ValueError, match="--benchmark: expected one of"):
        records.keep("paper-321", tmp_path)


def test_the_bundled_gpu_model_is_a_run_of_its_campaign():
    found = records.campaign_models("paper-320-varied", ROWS, ["bowling"], [0, 1, 2])
    assert [(name, scenario, row, seed) for name, _, scenario, row, seed in found] == \
        [("paper320_varied_bowling", "bowling", "warpgs", 0)]
    assert records.campaign_models("paper-320-varied", ROWS, ["cube_stacks"], [0]) == []
    assert records.campaign_models("paper-320-varied", ROWS, ["bowling"], [1, 2]) == []  # another seed
    assert records.campaign_models("paper-320", ROWS, ["bowling"], [0]) == []  # trained on another data spec
    gs_only = {"GS-Dynamics*": ROWS["GS-Dynamics*"]}
    assert records.campaign_models("paper-320-varied", gs_only, ["bowling"], [0]) == []  # another network
    hem = {"warpgs": {"hard_example_mining": True}}  # a row the model was not trained as
    assert records.campaign_models("paper-320-varied", hem, ["bowling"], [0]) == []


def test_a_row_of_no_overrides_does_not_claim_a_model_of_a_row_that_adds_one(monkeypatch):
    """Beside a rigid-prior row, the bundled model (no prior) is the plain row's, and a prior-trained model
    the prior row's only: it also holds every value of the plain row's (no) overrides."""
    with_prior = {**ROWS, "warpgs + rigid prior": {"model": {"prior": "rigid", "prior_friction": 0.48}}}
    found = records.campaign_models("paper-320-varied", with_prior, ["bowling"], [0])
    assert [(name, row) for name, _, _, row, _ in found] == [("paper320_varied_bowling", "warpgs")]
    _, info = records.resolve_checkpoint("paper320_varied_bowling")
    config = json.loads(json.dumps(info["train_config"]))
    config["model"].update(prior="rigid", prior_friction=0.48)
    monkeypatch.setattr(records, "bundled_checkpoints", lambda: ["prior_model"])
    monkeypatch.setattr(records, "resolve_checkpoint", lambda name: (None, {**info, "train_config": config}))
    found = records.campaign_models("paper-320-varied", with_prior, ["bowling"], [0])
    assert [(name, row) for name, _, _, row, _ in found] == [("prior_model", "warpgs + rigid prior")]
    # A call that trains only the plain row still tells the prior row's model from its own.
    plain = {"warpgs": with_prior["warpgs"]}
    assert "warpgs + rigid prior" in ROWS and records.campaign_models("paper-320-varied", plain, ["bowling"], [0]) == []
    config["model"]["prior_friction"] = 0.25  # neither row's
    assert records.campaign_models("paper-320-varied", with_prior, ["bowling"], [0]) == []


def campaign_data(root: Path, name: str = "paper-320-varied-v1", test_split: bool = True) -> Path:
    """The vendored bowling scene as a benchmark's test split."""
    if test_split:
        shutil.copytree(FIXTURE_ROOT / "bowling", root / "bowling")
    else:
        root.mkdir()
    (root / "benchmark.json").write_text(json.dumps({"name": name}))
    return root


def test_an_adopted_bundled_model_is_a_finished_run_of_the_study(tmp_path, capsys):
    data = campaign_data(tmp_path / "data")
    runs = tmp_path / "runs"
    begun = run_folder(runs, "bowling", "warpgs", 0)
    begun.mkdir(parents=True)
    (begun / "checkpoint.pt").write_bytes(b"seed 0 begun again")
    rows = tmp_path / "rows.json"
    rows.write_text(json.dumps(ROWS))
    listing = ["adopt", "--benchmark", "paper-320-varied", "--runs", str(runs), "--data", str(data),
               "--rows", str(rows), "--scenarios", "bowling", "--seeds", "0", "1", "--list"]
    records.main(listing)  # what run.sh asks before it gives adoption its time
    assert capsys.readouterr().out.splitlines() == [f"{begun} <- paper320_varied_bowling"]
    assert (begun / "checkpoint.pt").exists()  # only listed
    assert records.adopt_bundled("paper-320-varied", runs, data, ROWS, ["bowling"], [0]) == [begun]
    assert not (begun / "checkpoint.pt").exists() and not begun.with_name("seed0.staging").exists()
    assert json.loads((begun / "config.json").read_text())["seed"] == 0
    evaluation = finished_runs(ROWS, ["bowling"], [0], runs)["bowling"]["warpgs"][0]
    assert evaluation["warpgs (trained)"]["CD"] < evaluation["stay still"]["CD"]  # the model, rolled out
    assert records.adopt_bundled("paper-320-varied", runs, data, ROWS, ["bowling"], [0]) == []
    assert "evaluated in" in capsys.readouterr().out  # how long the adoption took, for the call's budget
    records.main(listing)
    assert capsys.readouterr().out == ""


def test_a_failed_adoption_leaves_the_run_as_it_was(tmp_path):
    runs = tmp_path / "runs"
    begun = run_folder(runs, "bowling", "warpgs", 0)
    begun.mkdir(parents=True)
    (begun / "checkpoint.pt").write_bytes(b"seed 0 begun again")
    with pytest.raises(ValueError, match="--data: .* holds 'paper-320-v1'"):  # another benchmark's data
        records.adopt_bundled("paper-320-varied", runs, campaign_data(tmp_path / "other", "paper-320-v1"), ROWS,
                              ["bowling"], [0])
    with pytest.raises(ValueError):  # the benchmark's data without its test split: the evaluation fails
        records.adopt_bundled("paper-320-varied", runs, campaign_data(tmp_path / "empty", test_split=False), ROWS,
                              ["bowling"], [0])
    assert (begun / "checkpoint.pt").read_bytes() == b"seed 0 begun again"
    assert sorted(p.name for p in begun.parent.iterdir()) == ["seed0"]  # no staging folder left


def test_the_command_line_names_a_bad_argument(tmp_path, capsys):
    bad_rows = tmp_path / "rows.json"
    bad_rows.write_text("{not json")
    adopt = ["adopt", "--benchmark", "paper-320-varied", "--runs", str(tmp_path)]
    for argv, message in [(["keep", "--benchmark", "paper-321", "--runs", str(tmp_path)], "--benchmark"),
                          (adopt + ["--data", str(tmp_path), "--rows", str(bad_rows)], "--rows"),
                          (adopt + ["--data", str(tmp_path), "--rows", str(bad_rows), "--scenarios", "domino"],
                           "--scenarios"),
                          (adopt, "needs --data")]:
        with pytest.raises(SystemExit):
            records.main(argv)
        assert message in capsys.readouterr().err


def _run_sh_row_selection(tmp_path: Path, rows: str) -> subprocess.CompletedProcess:
    """run.sh's selection of the call's rows (its inline Python), run as run.sh runs it."""
    script = (CAMPAIGN / "run.sh").read_text()
    start = script.index("python - \"$LOGS/rows.json\" \"$ROWS\" <<'PY'\n")
    code = script[script.index("\n", start) + 1:script.index("\nPY\n", start)]
    return subprocess.run([sys.executable, "-", str(tmp_path / "rows.json"), rows], input=code, text=True,
                          capture_output=True, cwd=CAMPAIGN.parents[1], timeout=60)


def test_run_sh_takes_rows_comma_separated_since_their_names_hold_spaces(tmp_path):
    done = _run_sh_row_selection(tmp_path, "GS-Dynamics*, warpgs + rigid prior")
    assert done.returncode == 0, done.stderr
    assert json.loads((tmp_path / "rows.json").read_text()) == {n: ROWS[n] for n in ("GS-Dynamics*",
                                                                                      "warpgs + rigid prior")}
    assert _run_sh_row_selection(tmp_path, "").returncode == 0
    assert list(json.loads((tmp_path / "rows.json").read_text())) == list(ROWS)
    done = _run_sh_row_selection(tmp_path, "warpgs + rigid")
    assert done.returncode != 0 and "ROWS names ['warpgs + rigid']" in done.stderr
