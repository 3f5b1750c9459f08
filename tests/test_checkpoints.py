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


# A vendored scene of each scenario from another simulator; each bundled model against stay still there on
# the scenarios it was trained for (CD [cm] / δ_avg [%]):
# - bowling: another engine (MuJoCo) simulated it and another renderer rendered it, not warpgs's generator;
#   default_quick 6.13 / 71.56, paper320_varied_bowling 8.76 / 69.67, against 11.42 / 67.50;
# - cube_stacks: the cross-simulator split's test scene 1 (newton's MuJoCo solver, the cross3 rig), where the
#   tower falls; default_quick 5.7 / 68.1 against 18.7 / 34.7.
FIXTURE_SCENARIOS = ("bowling", "cube_stacks")
MODEL_SCENES = [(name, scenario) for name in bundled_checkpoints()
                for scenario in resolve_checkpoint(name)[1]["scenarios"] if scenario in FIXTURE_SCENARIOS]


def test_every_bundled_model_is_checked_on_a_vendored_scene():
    assert {name for name, _ in MODEL_SCENES} == set(bundled_checkpoints())


@pytest.fixture(scope="module", params=MODEL_SCENES, ids=[f"{n}-{s}" for n, s in MODEL_SCENES])
def fixture_metrics(request):
    """A bundled model and stay still on a vendored scene from another simulator of a scenario it learned."""
    from warpgs.baselines import REFERENCE_PREDICTORS
    from warpgs.data import SceneDataset
    from warpgs.eval import evaluate_predictor
    from warpgs.model import rollout

    name, scenario = request.param
    model = wg.DynamicsModel.from_pretrained(name).eval()
    ds = SceneDataset(FIXTURE_ROOT, scenario, "test", future=1)
    trained = evaluate_predictor(lambda x, q, i, s: rollout(model, x, q, i, s), ds, images=False)
    still = evaluate_predictor(REFERENCE_PREDICTORS["stay still"], ds, images=False)
    return trained, still


def test_bundled_models_beat_stay_still_on_cd_on_another_simulators_scene(fixture_metrics):
    trained, still = fixture_metrics
    assert trained["CD"] < still["CD"], (trained["CD"], still["CD"])


def test_bundled_models_beat_stay_still_on_delta_on_another_simulators_scene(fixture_metrics):
    trained, still = fixture_metrics
    assert trained["delta_avg"] > still["delta_avg"], (trained["delta_avg"], still["delta_avg"])
