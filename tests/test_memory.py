"""Memory bounds at scale: nothing quadratic in the number of Gaussians (peak RSS of a fresh process)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"

# Runs in a fresh process so that ru_maxrss measures only this work (beyond what imports and inputs use).
SCRIPT = r"""
import json, resource, sys
sys.path.insert(0, sys.argv[1])
import torch, warp as wp
import warpgs as wg
from step import tower
from warpgs.core.metrics import chamfer_cm, delta_counts

n, with_step = int(sys.argv[2]), sys.argv[3] == "1"
peak = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # MiB
torch.manual_seed(0)
state = tower(n, "cpu")
x = wp.to_torch(state.positions)[2].clone()
target = x + 0.003 * torch.randn(n, 3)
out = {"inputs": peak()}
if with_step:
    model = wg.DynamicsModel().eval()
    nxt = state.zeros_like()
    wg.step(model, state, nxt)
    x = wp.to_torch(nxt.positions)[2].clone()
    out["step"] = peak()
out["chamfer_cm"] = chamfer_cm(x, target)
out["delta"] = delta_counts(x, target).tolist()
out["metrics"] = peak()
print(json.dumps(out))
"""


def _measure(n: int, with_step: bool) -> dict:
    env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536"}  # freed tensors leave RSS (see benchmarks/common.py)
    done = subprocess.run([sys.executable, "-c", SCRIPT, str(BENCHMARKS), str(n), "1" if with_step else "0"],
                          capture_output=True, text=True, timeout=3000, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_metrics_memory_is_linear_at_200k():
    """Chamfer and delta at 200k points: an all-pairs matrix would need 160 GB; the bound is 300 MiB."""
    r = _measure(200_000, with_step=False)
    assert r["metrics"] - r["inputs"] < 300, r
    assert 0 < r["chamfer_cm"] < 2


@pytest.mark.slow
def test_one_step_and_metrics_at_1m_gaussians_under_4_gib():
    """One model step (default ModelConfig) plus Chamfer / delta at 1M Gaussians on CPU: < 4 GiB above the inputs
    (measured 3.1 GiB for the step, about 5 minutes on one CPU thread)."""
    r = _measure(1_000_000, with_step=True)
    assert r["step"] - r["inputs"] < 4096, r
    assert r["metrics"] - r["inputs"] < 4096, r
    assert r["delta"][2] > 0.99 * 1_000_000
