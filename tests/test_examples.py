"""Examples run in their quick --test mode; the bundled checkpoint loads."""

import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import DEVICES

import warpgs as wg

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_bundled_checkpoint_loads_and_predicts():
    model = wg.DynamicsModel.from_pretrained().eval()
    assert isinstance(model.config, wg.ModelConfig)
    x = torch.rand(60, 3) * 0.1
    with torch.no_grad():
        nx, nq = model(torch.stack([x, x, x]), torch.tensor([[1.0, 0, 0, 0]]).repeat(60, 1), torch.zeros(60).long())
    assert bool(torch.isfinite(nx).all()) and bool(torch.isfinite(nq).all())


@pytest.mark.parametrize("flags", [(), pytest.param(("--device", "cuda", "--graph"), marks=[
    pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")])])
def test_warp_sim_example(flags):
    run = subprocess.run([sys.executable, str(EXAMPLES / "warp_sim_step.py"), "--test", *flags], capture_output=True,
                         text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "frame   3:" in run.stdout


def _run(*args, cwd=None):
    run = subprocess.run([sys.executable, *map(str, args)], capture_output=True, text=True, timeout=600, cwd=cwd)
    assert run.returncode == 0, run.stderr[-2000:]
    return run.stdout


def test_train_and_export_example(tmp_path):
    out = tmp_path / "rollout.usd"
    _run(EXAMPLES / "train_and_export.py", "--test", "--run", tmp_path / "run", "--out", out)
    r, = wg.read_usd(out)
    assert r.num_frames > 3 and (tmp_path / "run" / "model.pt").is_file()


def test_newton_push_then_read_back_examples(tmp_path):
    usd = tmp_path / "push.usda"
    stdout = _run(EXAMPLES / "newton_push.py", "--test", "--out", usd)
    assert "ball moved" in stdout
    r, = wg.read_usd(usd)
    assert r.name == "newton_push" and r.num_frames == 5 and r.input_frames == 3
    ball = r.hard_object_ids == 0
    assert float((r.positions[2, ball] - r.positions[0, ball]).norm(dim=1).mean()) > 0.05  # newton rolled it
    png = tmp_path / "frame.png"
    stdout = _run(EXAMPLES / "read_usd_rollout.py", usd, "--png", png)
    assert "newton_push: 5 frames (3 given)" in stdout and png.stat().st_size > 0


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_newton_push_example_on_cuda(tmp_path):
    stdout = _run(EXAMPLES / "newton_push.py", "--test", "--device", "cuda", "--out", "")
    assert "on cuda:0" in stdout


def _losses(stdout):
    return [float(line.split("image loss ")[1].split(",")[0]) for line in stdout.splitlines() if "image loss" in line]


@pytest.mark.parametrize("device", DEVICES)
def test_tape_push_velocity_example(device):
    losses = _losses(_run(EXAMPLES / "tape_push_velocity.py", "--test", "--device", device))
    assert len(losses) == 3 and losses[-1] < losses[0]  # the push found through wp.Tape gradients improves
