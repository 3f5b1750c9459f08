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


def test_the_default_model_beats_stay_still_on_the_other_engines_fixture_scene():
    """The vendored fixture was simulated and rendered by another engine (MuJoCo), not by warpgs's generator.

    Measured with the bundled model: CD 9.99 against 11.42 cm, delta_avg 69.6 against 67.5 %."""
    from warpgs.baselines import REFERENCE_PREDICTORS
    from warpgs.data import SceneDataset
    from warpgs.eval import evaluate_predictor
    from warpgs.model import rollout

    model = wg.DynamicsModel.from_pretrained().eval()
    ds = SceneDataset(FIXTURE_ROOT, "bowling", "test", future=1)
    trained = evaluate_predictor(lambda x, q, i, s: rollout(model, x, q, i, s), ds, images=False)
    still = evaluate_predictor(REFERENCE_PREDICTORS["stay still"], ds, images=False)
    assert trained["CD"] < still["CD"] and trained["delta_avg"] > still["delta_avg"], (trained["CD"], still["CD"],
                                                                                     trained["delta_avg"],
                                                                                     still["delta_avg"])
