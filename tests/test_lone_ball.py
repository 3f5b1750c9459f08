"""benchmarks/lone_ball.py: the speed a model lets a ball keep that rolls alone."""

import sys
from pathlib import Path

import pytest
import torch

import warpgs as wg
from warpgs.model.priors import contact_slip

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import lone_ball  # noqa: E402


def test_the_ball_rolls_without_slipping_at_the_speed_asked():
    x, q, ids = lone_ball.rolling_ball(150, 0.04, 0.04)
    assert x.shape == (3, 150, 3) and q.shape == (150, 4) and ids.shape == (150,)
    assert torch.allclose(x[0, :, 2].amin(), torch.tensor(0.0), atol=2e-3)  # resting on the table
    centres = x.mean(1)
    assert (centres[1:] - centres[:-1]).norm(dim=1).tolist() == pytest.approx([0.04, 0.04], abs=1e-5)
    group = torch.zeros(150, dtype=torch.long)
    assert float(contact_slip(x[1], x[2], group, 1).norm()) < 1e-4


def kept(capsys, model_file: Path) -> float:
    lone_ball.main(["--model", str(model_file), "--steps", "4"])
    row = [line for line in capsys.readouterr().out.splitlines() if line.startswith(f"| {model_file}")]
    return float(row[0].split("|")[-2])


def test_an_untrained_rigid_prior_model_keeps_the_lone_balls_speed(capsys, tmp_path):
    """The probe measures what a network adds: its prior alone (an untrained network adds nothing) turns the
    round body about its centre with no slip, so no friction, and the ball rolls on at its speed."""
    torch.manual_seed(0)
    wg.DynamicsModel(wg.ModelConfig(widths=[8, 16, 16], k=8, prior="rigid", prior_friction=0.25)).save(
        tmp_path / "rigid.pt")
    assert kept(capsys, tmp_path / "rigid.pt") == pytest.approx(1.0, abs=0.02)


def test_bad_arguments_are_refused():
    with pytest.raises(SystemExit):
        lone_ball.main(["--model", "default_quick", "--speed", "0"])
