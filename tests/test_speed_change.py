"""The one-step speed-change diagnosis (``python -m warpgs.eval --speed-change``): rows, table and command."""

import pytest
import torch
from conftest import FIXTURE_ROOT

import warpgs as wg
from warpgs.data import SceneDataset
from warpgs.eval import speed_change_table, speed_changes
from warpgs.eval.__main__ import main as eval_main
from warpgs.eval.motion import MIN_SPEED_CM


@pytest.fixture(scope="module")
def fixture_dataset():
    return SceneDataset(FIXTURE_ROOT, "bowling", "test", future=1)


def test_an_untrained_rigid_prior_keeps_every_moving_objects_speed(fixture_dataset):
    torch.manual_seed(0)
    model = wg.DynamicsModel(wg.ModelConfig(widths=[8, 16, 16], k=8, prior="rigid"))
    rows = speed_changes(model, fixture_dataset)
    assert rows and {r["kind"] for r in rows} <= {"ball", "pin"} and any(r["kind"] == "ball" for r in rows)
    assert all(r["speed"] >= MIN_SPEED_CM for r in rows)
    # The rigid prior repeats each object's last motion: in the table plane its speed does not change.
    assert max(abs(r["predicted"]) for r in rows) < 1e-3

    # The labels' change, recomputed from the poses for the ball at the first window.
    scene = fixture_dataset.scenes[0]
    g = scene.gaussians(0)
    x, _ = scene.moved(g, 0, range(4))
    first = [r for r in rows if r["start"] == 0 and r["kind"] == "ball"]
    ball = [m for m in range(scene.num_objects) if str(scene.ground_truth()["kinds"][m]) == "ball"][0]
    c = x[:, g.object_ids == ball].double().mean(1)[:, :2]
    last = c[2] - c[1]
    expected = 100 * (float((c[3] - c[2]) @ last / last.norm()) - float(last.norm()))
    assert len(first) == 1 and first[0]["target"] == pytest.approx(expected, abs=1e-3)
    assert first[0]["speed"] == pytest.approx(100 * float(last.norm()), abs=1e-3)
    # Every window the poses cover, as training windows are (the last input frame is the fourth from the end).
    assert max(r["start"] for r in rows) == len(scene.poses) - 4


def test_the_rows_are_in_centimetres_a_frame_and_the_fixture_ball_rolls(fixture_dataset):
    torch.manual_seed(0)
    rows = speed_changes(wg.DynamicsModel(wg.ModelConfig(widths=[8, 16, 16], k=8, prior="rigid")), fixture_dataset)
    ball = [r for r in rows if r["kind"] == "ball"]
    # The other engine's ball rolls without slipping at 2.7-4.9 cm a frame; a struck pin slides.
    assert len(ball) == 20 and all(r["speed"] > 2.5 and r["slip"] < 1.0 for r in ball)
    assert max(r["slip"] for r in rows if r["kind"] == "pin") > 2.5


def test_soft_ids_give_the_labels_of_the_hard_ids(fixture_dataset):
    torch.manual_seed(0)
    model = wg.DynamicsModel(wg.ModelConfig(widths=[8, 16, 16], k=8, prior="rigid"))
    hard = speed_changes(model, fixture_dataset)
    soft = speed_changes(model, SceneDataset(FIXTURE_ROOT, "bowling", "test", future=1, id_mode="soft"))
    # Centres and slips come from each object's own (denoised hard) Gaussians, whatever ids the model reads.
    assert [(r["start"], r["kind"]) for r in soft] == [(r["start"], r["kind"]) for r in hard]
    for key in ("speed", "slip", "target"):
        assert [r[key] for r in soft] == pytest.approx([r[key] for r in hard], abs=1e-4)


def test_the_table_averages_rows_by_kind_and_slip():
    rows = [{"kind": "ball", "slip": 0.2, "speed": 4.0, "target": 0.0, "predicted": -0.4},
            {"kind": "ball", "slip": 0.6, "speed": 2.0, "target": -0.2, "predicted": -0.4},
            {"kind": "pin", "slip": 3.0, "speed": 5.0, "target": -0.5, "predicted": -0.4}]
    table = speed_change_table(rows).splitlines()
    assert table[2] == "| ball | 0 – 1 | 2 | 3.00 | -0.10 | -0.40 | -0.30 |"
    assert table[3] == "| pin | ≥ 2.5 | 1 | 5.00 | -0.50 | -0.40 | +0.10 |"
    assert len(table) == 4
    assert speed_change_table([]).startswith("No object moved")


def test_speed_changes_refuses_what_is_not_a_model(fixture_dataset):
    with pytest.raises(TypeError, match="model: expected a warpgs.DynamicsModel"):
        speed_changes("default_quick", fixture_dataset)


def test_the_command_prints_the_table_of_a_bundled_model(capsys):
    eval_main(["--checkpoint", "default_quick", "--data", str(FIXTURE_ROOT), "--scenario", "bowling", "--speed-change"])
    out = capsys.readouterr().out
    assert "bowling, one-step speed change" in out and "| ball | 0 – 1 |" in out
    for args, message in ((["--checkpoint", "default_quick", "--speed-change"], "--checkpoint needs --data"),
                          (["--checkpoint", "default_quick", "--data", str(FIXTURE_ROOT), "--speed-change", "--reuse"],
                           "--reuse do not apply"),
                          (["--run", str(FIXTURE_ROOT), "--scenario", "bowling"], "--scenario: with --run only")):
        with pytest.raises(SystemExit):
            eval_main(args)
        assert message in capsys.readouterr().err
