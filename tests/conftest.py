"""Shared test fixtures: the paper-layout fixture scene, random scenes, and per-device runs."""

from pathlib import Path

import pytest
import torch

# One scene in the paper's released formats, written by independent code (see fixtures/README.md).
FIXTURE_ROOT = Path(__file__).resolve().parent / "fixtures" / "paper_layout"
FIXTURE_SCENE = FIXTURE_ROOT / "bowling" / "test" / "scene_00000"


def _cuda_available() -> bool:
    try:
        import warp as wp

        import warpgs.utils.bridge  # noqa: F401  (quiets Warp before init)

        wp.init()
        return torch.cuda.is_available() and wp.is_cuda_available()
    except Exception:
        return False


# Tests written once and run per device: CPU always, CUDA under the gpu marker.
DEVICES = ["cpu", pytest.param("cuda", marks=[pytest.mark.gpu,
                                               pytest.mark.skipif(not _cuda_available(), reason="no CUDA device")])]


@pytest.fixture
def fixture_scene() -> Path:
    assert FIXTURE_SCENE.is_dir(), f"fixture scene missing: {FIXTURE_SCENE}"
    return FIXTURE_SCENE


def make_fixture_run(run: Path, evaluation: dict | None = None) -> Path:
    """A run folder over the fixture scene: a small untrained model, config.json and, if given, eval.json."""
    import json

    import warpgs as wg

    torch.manual_seed(0)
    wg.DynamicsModel(wg.ModelConfig(widths=[8, 16, 16], k=8)).save(run / "model.pt")
    (run / "config.json").write_text(json.dumps({"data": str(FIXTURE_ROOT), "scenarios": ["bowling"],
                                                 "id_mode": "vote"}))
    if evaluation is not None:
        (run / "eval.json").write_text(json.dumps(evaluation))
    return run


def random_gaussians(n: int = 50, sh_degree: int = 3, seed: int = 0, dtype=torch.float32, object_ids=None,
                     device="cpu"):
    """A random, valid scene of ``n`` Gaussians."""
    import warpgs as wg

    gen = torch.Generator().manual_seed(seed)
    k = (sh_degree + 1) ** 2
    ids = None
    if object_ids == "hard":
        ids = torch.randint(0, 3, (n,), generator=gen)
    elif object_ids == "soft":
        ids = torch.softmax(torch.randn(n, 3, generator=gen, dtype=dtype), dim=1)
    g = wg.Gaussians(
        means=torch.rand(n, 3, generator=gen, dtype=dtype) * 0.4 - 0.2,
        quats=torch.randn(n, 4, generator=gen, dtype=dtype) + torch.tensor([2.0, 0, 0, 0], dtype=dtype),
        log_scales=torch.rand(n, 3, generator=gen, dtype=dtype) * 2 - 5,
        logit_opacities=torch.randn(n, generator=gen, dtype=dtype),
        sh=torch.randn(n, k, 3, generator=gen, dtype=dtype) * 0.5,
        object_ids=ids,
    )
    return g.to(device)
