"""Examples run in their quick --test mode; the bundled checkpoint loads."""

import subprocess
import sys
from pathlib import Path

import torch

import warpgs as wg

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_bundled_checkpoint_loads_and_predicts():
    model = wg.DynamicsModel.from_pretrained().eval()
    assert isinstance(model.config, wg.ModelConfig)
    x = torch.rand(60, 3) * 0.1
    with torch.no_grad():
        nx, nq = model(torch.stack([x, x, x]), torch.tensor([[1.0, 0, 0, 0]]).repeat(60, 1), torch.zeros(60).long())
    assert bool(torch.isfinite(nx).all()) and bool(torch.isfinite(nq).all())


def test_warp_sim_example():
    run = subprocess.run([sys.executable, str(EXAMPLES / "warp_sim_step.py"), "--test"], capture_output=True,
                         text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "frame   3:" in run.stdout
