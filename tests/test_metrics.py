"""Metrics against hand-computed cases and an independent SSIM; the reference predictors."""

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter

from warpgs.baselines import constant_velocity, constant_velocity_gravity, stay_still
from warpgs.core.metrics import chamfer_cm, delta_avg, delta_counts, psnr, ssim


def test_chamfer_on_constructed_sets():
    a = torch.tensor([[0.0, 0, 0], [1.0, 0, 0]])
    b = torch.tensor([[0.0, 0.03, 0], [1.0, 0, 0.01], [5.0, 0, 0]])
    # a->b: 0.03, 0.01 (mean 0.02); b->a: 0.03, 0.01, 4.0 (mean 1.3467) -> in cm
    assert chamfer_cm(a, b) == pytest.approx(100 * (0.02 + (0.03 + 0.01 + 4.0) / 3), rel=1e-5)
    pts = torch.rand(500, 3)
    assert chamfer_cm(pts, pts) == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError, match="non-empty"):
        chamfer_cm(pts, torch.zeros(0, 3))


def test_delta_avg_pools_over_points():
    target = torch.zeros(4, 3)
    pred = torch.tensor([[0.04, 0, 0], [0.0, 0.08, 0], [0.0, 0, 0.15], [0.3, 0, 0]])
    counts = delta_counts(pred, target)
    assert counts.tolist() == [1, 2, 3]
    assert delta_avg(counts, 4) == pytest.approx(100 * (1 + 2 + 3) / 12)
    both = delta_counts(pred, target) + delta_counts(target, target)  # a second "scene" with 4 exact points
    assert delta_avg(both, 8) == pytest.approx(100 * (5 + 6 + 7) / 24)


def _ssim_reference(x, y):
    """Wang et al. 2004 with an 11-tap Gaussian window (sigma 1.5), valid region, per channel, in numpy."""
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    vals = []
    for ch in range(3):
        a, b = x[..., ch].astype(np.float64), y[..., ch].astype(np.float64)
        f = lambda z: gaussian_filter(z, 1.5, truncate=(11 // 2) / 1.5, mode="constant")[5:-5, 5:-5]  # noqa: E731
        mu_a, mu_b = f(a), f(b)
        va, vb, cov = f(a * a) - mu_a ** 2, f(b * b) - mu_b ** 2, f(a * b) - mu_a * mu_b
        s = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (va + vb + c2))
        vals.append(s.mean())
    return float(np.mean(vals))


def test_ssim_matches_an_independent_implementation_and_psnr_by_hand():
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(2, 40, 50, 3, generator=gen)
    y = (x + 0.1 * torch.randn(2, 40, 50, 3, generator=gen)).clamp(0, 1)
    ours = ssim(x, y)
    for i in range(2):
        assert float(ours[i]) == pytest.approx(_ssim_reference(x[i].numpy(), y[i].numpy()), abs=2e-3)
    assert float(ssim(x, x)[0]) == pytest.approx(1.0, abs=1e-6)
    mse = ((x - y) ** 2).mean(dim=(1, 2, 3))
    assert torch.allclose(psnr(x, y), 10 * torch.log10(1 / mse))


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_ssim_on_cuda_matches_the_cpu():
    # cuDNN may run float32 convolutions in TF32; SSIM's E[x^2] - mu^2 would not survive it.
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(4, 240, 320, 3, generator=gen)
    y = (x + 0.05 * torch.randn(4, 240, 320, 3, generator=gen)).clamp(0, 1)
    torch.testing.assert_close(ssim(x.cuda(), y.cuda()).cpu(), ssim(x, y), rtol=0, atol=1e-5)


def test_reference_predictors():
    x0 = torch.tensor([[0.0, 0, 0.05], [0.1, 0, 0.05], [0.0, 0.2, 0.3]])
    v = torch.tensor([[0.01, 0, 0], [0.01, 0, 0], [0.0, 0, -0.02]])
    positions = torch.stack([x0 - 2 * v, x0 - v, x0])
    quats = torch.tensor([[1.0, 0, 0, 0]]).repeat(3, 1)
    ids = torch.tensor([0, 0, 1])
    still, _ = stay_still(positions, quats, ids, 4)
    assert torch.equal(still, x0.expand(4, -1, -1))
    cv, _ = constant_velocity(positions, quats, ids, 4)
    assert torch.allclose(cv[3], x0 + 4 * v)
    cvg, _ = constant_velocity_gravity(positions, quats, ids, 30)
    assert float(cvg[:, :, 2].min()) >= -1e-7  # lifted onto the table, never below it
    assert float(cvg[-1, 2, 2]) == pytest.approx(0.0, abs=1e-6)  # the falling object landed
    # object 0 rests on the table: its lowest point stays at z = 0.05 - 0 (nothing lower), sliding in x
    assert torch.allclose(cvg[-1, :2, 0], x0[:2, 0] + 30 * v[:2, 0], atol=1e-5)


def test_summary_over_runs_is_mean_and_std(tmp_path):
    import json

    from warpgs.eval import summarize_runs

    runs = []
    for i, (cd, delta) in enumerate([(10.0, 40.0), (14.0, 50.0)]):
        run = tmp_path / f"seed{i}"
        run.mkdir()
        rows = {"warpgs (trained)": {"PSNR": 20.0 + i, "SSIM": 0.5, "LPIPS": None, "CD": cd, "delta_avg": delta,
                                     "outcome_accuracy": 0.5 + 0.25 * i},
                "constant velocity": {"PSNR": 18.0, "SSIM": 0.4, "LPIPS": None, "CD": 20.0, "delta_avg": 30.0}}
        (run / "eval.json").write_text(json.dumps({"bowling": rows}))
        runs.append(run)
    text = summarize_runs(runs)
    # std is the sample standard deviation: |10 - 14| / sqrt(2)
    assert "| warpgs (trained) | 20.50 ± 0.71 | 0.500 ± 0.000 | n/a | 12.00 ± 2.83 | 45.00 ± 7.07 |" in text
    assert "| constant velocity | 18.00 ± 0.00 |" in text and "warpgs (trained) 62%" in text
    with pytest.raises(ValueError, match="eval.json"):
        summarize_runs([tmp_path / "missing"])


def test_eval_cli_summarises_several_runs(tmp_path, capsys):
    import json

    from warpgs.eval.__main__ import main

    runs = []
    for i in range(2):
        run = tmp_path / f"seed{i}"
        run.mkdir()
        (run / "eval.json").write_text(json.dumps({"cube_stacks": {"warpgs (trained)": {
            "PSNR": 20.0, "SSIM": 0.5, "LPIPS": None, "CD": 10.0 + 2 * i, "delta_avg": 40.0}}}))
        runs += ["--run", str(run)]
    main(runs + ["--reuse", "--out", str(tmp_path / "summary.md")])
    printed = capsys.readouterr().out
    assert "mean ± std over 2 runs" in printed and "11.00 ± 1.41" in printed
    assert (tmp_path / "summary.md").read_text().strip() == printed.strip()
