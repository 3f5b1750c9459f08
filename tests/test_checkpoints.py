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


@pytest.fixture(scope="module")
def fixture_metrics():
    """The bundled default model and stay still on the vendored fixture scene, which another engine (MuJoCo)
    simulated and another renderer rendered, not warpgs's generator."""
    from warpgs.baselines import REFERENCE_PREDICTORS
    from warpgs.data import SceneDataset
    from warpgs.eval import evaluate_predictor
    from warpgs.model import rollout

    model = wg.DynamicsModel.from_pretrained().eval()
    ds = SceneDataset(FIXTURE_ROOT, "bowling", "test", future=1)
    trained = evaluate_predictor(lambda x, q, i, s: rollout(model, x, q, i, s), ds, images=False)
    still = evaluate_predictor(REFERENCE_PREDICTORS["stay still"], ds, images=False)
    return trained, still


def test_the_default_model_beats_stay_still_on_cd_on_the_other_engines_fixture_scene(fixture_metrics):
    """Measured with the bundled model: CD 6.13 against 11.42 cm."""
    trained, still = fixture_metrics
    assert trained["CD"] < still["CD"], (trained["CD"], still["CD"])


def test_the_default_model_beats_stay_still_on_delta_on_the_other_engines_fixture_scene(fixture_metrics):
    """Measured with the bundled model: δ_avg 71.56 against 67.50 %."""
    trained, still = fixture_metrics
    assert trained["delta_avg"] > still["delta_avg"], (trained["delta_avg"], still["delta_avg"])
