"""Training: a tiny end-to-end run, exact resume after an interruption, configuration handling."""

import dataclasses
import json
import shutil

import pytest
import torch

import warpgs as wg
from warpgs.data.generate import generate_dataset
from warpgs.data import SceneDataset
from warpgs.train import TrainConfig, _sample_to, batch_loss, config_from_args, train


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    for split in ("train", "test"):
        generate_dataset(root, "bowling", split, scenes=1, seed=5, width=64, height=48, num_frames=8,
                         gaussians_per_object=60, progress=False)
    return root


def tiny_config(root, **overrides):
    values = dict(data=str(root), scenarios=("bowling",), batch_size=2, epochs=2, samples_per_scene=4,
                  hard_example_mining=True, rotation_augmentation=True, seed=1, evaluate=False,
                  model={"widths": [8, 16, 16], "k": 8})
    return TrainConfig(**{**values, **overrides})


def test_resume_after_interruption_matches_an_uninterrupted_run(tiny_root, tmp_path):
    cfg = tiny_config(tiny_root)
    full = train(cfg, tmp_path / "full", progress=False)
    interrupted = tmp_path / "interrupted"
    train(cfg, interrupted, stop_after_steps=3, progress=False)  # killed inside epoch 2 (2 steps per epoch)
    resumed = train(cfg, interrupted, resume=True, progress=False)
    for (name, a), b in zip(full.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), name
    # The run folder: resolved config, checkpoint, metrics log, final model.
    assert json.loads((interrupted / "config.json").read_text())["data"] == str(tiny_root)
    assert (interrupted / "checkpoint.pt").exists() and (interrupted / "model.pt").exists()
    records = [json.loads(line) for line in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in records if "event" not in r]
    assert len(losses) == 4 and all(torch.isfinite(torch.tensor(losses)))
    wg.DynamicsModel.load(interrupted / "model.pt")


def test_training_reduces_the_loss_and_evaluates(tiny_root, tmp_path):
    cfg = tiny_config(tiny_root, evaluate=True, epochs=4, samples_per_scene=8, hard_example_mining=False, lr=3e-3,
                      rotation_augmentation=False)
    torch.manual_seed(cfg.seed)
    initial = wg.DynamicsModel(wg.ModelConfig(**cfg.model))  # the run starts from these weights
    trained = train(cfg, tmp_path / "run", progress=False)
    ds = SceneDataset(tiny_root, "bowling", "train", cfg.future)
    samples = [ds[i] for i in range(len(ds))]
    # The rendering term is dominated by what no motion can fix (imperfect Gaussians); the position
    # term measures the motion itself.
    pos_only = dataclasses.replace(cfg, lambda_rend=0.0)
    with torch.no_grad():
        before = batch_loss(initial.eval(), samples, pos_only).mean()
        after = batch_loss(trained.eval(), samples, pos_only).mean()
    assert after < 0.9 * before, f"training did not reduce the position loss: {before:.2e} -> {after:.2e}"
    report = (tmp_path / "run" / "eval.md").read_text()
    assert "warpgs (trained)" in report and "constant velocity" in report and "n/a" in report
    results = json.loads((tmp_path / "run" / "eval.json").read_text())["bowling"]
    assert {"PSNR", "SSIM", "LPIPS", "CD", "delta_avg", "outcome_accuracy"} <= set(results["stay still"])
    assert results["stay still"]["LPIPS"] is None  # reported as unavailable, never a made-up value
    assert (tmp_path / "run" / "videos" / "bowling" / "scene_00000.mp4").stat().st_size > 0
    assert (tmp_path / "run" / "plots" / "bowling_position_error_cm_per_frame.png").exists()
    assert any((tmp_path / "run" / "tensorboard").iterdir())


def test_resume_refuses_a_different_configuration(tiny_root, tmp_path):
    train(tiny_config(tiny_root), tmp_path / "r", stop_after_steps=1, progress=False)
    with pytest.raises(ValueError, match="differs from this run"):
        train(tiny_config(tiny_root, lr=0.5), tmp_path / "r", resume=True, progress=False)


def test_config_presets_files_and_overrides(tmp_path):
    cfg = config_from_args("quick", None, ["epochs=7", "scenarios=[\"bowling\"]"], None)
    assert cfg.epochs == 7 and cfg.scenarios == ("bowling",) and not cfg.hard_example_mining
    (tmp_path / "c.json").write_text(json.dumps({"lr": 0.01}))
    assert config_from_args("paper", tmp_path / "c.json", [], "/data").lr == 0.01
    assert config_from_args("paper", None, [], None).batch_size == 12
    with pytest.raises(ValueError, match="--preset"):
        config_from_args("huge", None, [], None)
    with pytest.raises(ValueError, match="unknown TrainConfig fields"):
        config_from_args("quick", None, ["epoch=3"], None)
    with pytest.raises(ValueError, match="key=value"):
        config_from_args("quick", None, ["epochs"], None)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_training_on_cuda_matches_cpu(tmp_path, fixture_scene):
    # The vendored fixture scene as training data (generating scenes needs Warp's CPU compiler).
    root = tmp_path / "data"
    shutil.copytree(fixture_scene, root / "bowling" / "train" / "scene_00000")
    cfg = tiny_config(root, device="cuda", epochs=1, samples_per_scene=2)
    ds = SceneDataset(root, "bowling", "train", cfg.future)
    samples = [ds[i] for i in range(2)]
    torch.manual_seed(0)
    model = wg.DynamicsModel(wg.ModelConfig(**cfg.model))
    import warp as wp

    if wp.is_cpu_available():  # a Warp build without its CPU compiler (bare GPU test machines) cannot compare
        with torch.no_grad():
            cpu = batch_loss(model, samples, cfg)
            gpu = batch_loss(model.to("cuda"), [_sample_to(s, torch.device("cuda")) for s in samples], cfg)
        torch.testing.assert_close(gpu.cpu(), cpu, rtol=1e-3, atol=1e-5)
    trained = train(cfg, tmp_path / "run", progress=False)
    assert next(trained.parameters()).is_cuda
    assert all(torch.isfinite(p).all() for p in trained.parameters())
