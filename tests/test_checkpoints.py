"""The bundled models: found by name, described, evaluated on any data root."""

import pytest
from conftest import FIXTURE_ROOT

import warpgs as wg
from warpgs.eval import evaluate_checkpoint
from warpgs.model import bundled_checkpoints, resolve_checkpoint


def test_bundled_models_load_by_name():
    assert "default_quick" in bundled_checkpoints()
    for name in bundled_checkpoints():
        path, info = resolve_checkpoint(name)
        assert path.name == f"{name}.pt"
        wg.DynamicsModel.from_pretrained(name)
    with pytest.raises(ValueError, match="neither a bundled model"):
        resolve_checkpoint("no_such_model")


def test_a_bundled_model_is_evaluated_on_any_data_root(tmp_path):
    report = evaluate_checkpoint("default_quick", FIXTURE_ROOT, tmp_path, ["bowling"], progress=False)
    assert "## bowling (1 test scenes)" in report and "default_quick.pt" in report
    assert (tmp_path / "eval.json").is_file() and (tmp_path / "videos" / "bowling" / "scene_00000.mp4").is_file()
