"""Training: a tiny end-to-end run, exact resume after an interruption, configuration handling."""

import dataclasses
import json
import math
import multiprocessing as mp
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import warpgs as wg
from warpgs.data import Sample, SceneDataset
from warpgs.data.generate import generate_dataset
from warpgs.train import (
    PRESETS,
    LossConfig,
    OptimizerConfig,
    TrainConfig,
    batch_loss,
    config_from_args,
    lr_factor,
    plot_learning_curve,
    position_loss,
    train,
)
from warpgs.train.loop import _sample_to, _WindowReader
from warpgs.utils.typed_config import build, merge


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
    return build(TrainConfig, merge(values, overrides))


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
    # Where each step's time went: the loader wait, the copy and augmentation, the step itself.
    assert all(r[k] >= 0 for r in records if "event" not in r for k in ("wait_s", "prep_s", "step_s"))
    wg.DynamicsModel.load(interrupted / "model.pt")


def test_a_run_stopped_by_its_time_budget_resumes_mid_epoch_as_if_never_stopped(tiny_root, tmp_path):
    # samples_per_scene=6, batch 2: 3 batches an epoch, so a stop after any step but an epoch's last is mid-epoch.
    cfg = tiny_config(tiny_root, samples_per_scene=6, views_per_step=2)
    full = train(cfg, tmp_path / "full", progress=False)
    split = tmp_path / "split"
    stops = 0
    train(cfg, split, progress=False, stop_after_minutes=1e-9)  # past the budget after the first step
    while not (split / "model.pt").exists():
        stops += 1
        assert stops < 10
        train(cfg, split, resume=True, progress=False, stop_after_minutes=1e-9)
    resumed = wg.DynamicsModel.load(split / "model.pt")
    for (name, a), b in zip(full.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), name
    records = [json.loads(line) for line in (split / "metrics.jsonl").read_text().splitlines()]
    stopped = [r for r in records if r.get("event") == "stopped"]
    assert len(stopped) == stops and all(0 < r["batch"] < 3 for r in stopped)
    assert [r["step"] for r in records if "loss" in r] == list(range(1, 7))  # each step logged once
    with pytest.raises(ValueError, match="stop_after_minutes"):
        train(cfg, tmp_path / "bad", progress=False, stop_after_minutes=0)


def test_training_reduces_the_loss_and_evaluates(tiny_root, tmp_path):
    cfg = tiny_config(tiny_root, evaluate=True, epochs=4, samples_per_scene=8, hard_example_mining=False,
                      optimizer={"lr": 3e-3, "warmup_epochs": 0.0}, rotation_augmentation=False,
                      cross_data=str(tiny_root))
    torch.manual_seed(cfg.seed)
    initial = wg.DynamicsModel(cfg.model)  # the run starts from these weights
    trained = train(cfg, tmp_path / "run", progress=False)
    ds = SceneDataset(tiny_root, "bowling", "train", cfg.future)
    samples = [ds[i] for i in range(len(ds))]
    # The rendering term is dominated by what no motion can fix (imperfect Gaussians); the position
    # term measures the motion itself.
    pos_only = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, lambda_rend=0.0))
    with torch.no_grad():
        before = batch_loss(initial.eval(), samples, pos_only).mean()
        after = batch_loss(trained.eval(), samples, pos_only).mean()
    assert after < 0.9 * before, f"training did not reduce the position loss: {before:.2e} -> {after:.2e}"
    report = (tmp_path / "run" / "eval.md").read_text()
    assert "warpgs (trained)" in report and "constant velocity" in report and "n/a" in report
    assert "the 'warpgs' network" in report
    results = json.loads((tmp_path / "run" / "eval.json").read_text())["bowling"]
    assert {"PSNR", "SSIM", "LPIPS", "CD", "delta_avg", "outcome_accuracy"} <= set(results["stay still"])
    assert results["stay still"]["LPIPS"] is None  # reported as unavailable, never a made-up value
    seconds = results["warpgs (trained)"]["seconds"]  # where the evaluation's time went
    assert set(seconds) == {"reading", "rollout", "images", "scoring"} and seconds["images"] > 0
    assert (tmp_path / "run" / "videos" / "bowling" / "scene_00000.mp4").stat().st_size > 0
    assert (tmp_path / "run" / "plots" / "bowling_position_error_cm_per_frame.png").exists()
    assert any((tmp_path / "run" / "tensorboard").iterdir())
    # The second test root (the cross-simulator split by default) is reported on its own.
    assert "cross-simulator split" in (tmp_path / "run" / "cross" / "eval.md").read_text()
    assert set(json.loads((tmp_path / "run" / "cross" / "eval.json").read_text())) == {"bowling"}


def test_resume_refuses_a_different_configuration(tiny_root, tmp_path):
    train(tiny_config(tiny_root), tmp_path / "r", stop_after_steps=1, progress=False)
    with pytest.raises(ValueError, match="differs from this run"):
        train(tiny_config(tiny_root, optimizer={"lr": 0.5}), tmp_path / "r", resume=True, progress=False)


def test_config_presets_files_and_overrides(tmp_path):
    cfg = config_from_args("quick", None, ["epochs=7", "scenarios=[\"bowling\"]"], None)
    assert cfg.epochs == 7 and cfg.scenarios == ("bowling",) and not cfg.hard_example_mining
    cfg = config_from_args("quick", None, ["scenarios=bowling,cube_stacks"], None)
    assert cfg.scenarios == ("bowling", "cube_stacks")
    assert config_from_args("quick", None, ["scenarios=bowling"], None).scenarios == ("bowling",)  # not letters
    (tmp_path / "c.json").write_text(json.dumps({"optimizer": {"lr": 0.01}}))
    cfg = config_from_args("paper", tmp_path / "c.json", ["model.k=8", "loss.position_sum_xyz=false"], "/data",
                           "bowling")
    assert cfg.optimizer.lr == 0.01 and cfg.optimizer.name == "adamw" and cfg.model.k == (8, 8, 8)
    assert cfg.model.block == "bottleneck" and cfg.model.head_hidden == (256, 256, 256)  # the released model
    assert cfg.loss.position_sum_xyz is False and cfg.scenarios == ("bowling",) and cfg.batch_size == 12
    with pytest.raises(ValueError, match="--scenario: the paper preset trains one scenario per run"):
        config_from_args("paper", None, [], None)
    with pytest.raises(ValueError, match="--preset"):
        config_from_args("huge", None, [], None)
    with pytest.raises(ValueError, match="unknown TrainConfig field 'epoch'"):
        config_from_args("quick", None, ["epoch=3"], None)
    with pytest.raises(ValueError, match="unknown OptimizerConfig field 'optimizer.rate'"):
        config_from_args("quick", None, ["optimizer.rate=3"], None)
    with pytest.raises(ValueError, match="key=value"):
        config_from_args("quick", None, ["epochs"], None)
    with pytest.raises(ValueError, match="epochs: expected an integer, got 1.5"):
        config_from_args("quick", None, ["epochs=1.5"], None)
    with pytest.raises(ValueError, match="cannot read 'abc'"):
        config_from_args("quick", None, ["epochs=abc"], None)
    with pytest.raises(ValueError, match="epochs: expected an int >= 1, got -1"):
        config_from_args("quick", None, ["epochs=-1"], None)
    with pytest.raises(ValueError, match="samples_per_scene: expected an int >= 1, got 0"):
        config_from_args("quick", None, ["samples_per_scene=0"], None)
    medium, quick = config_from_args("medium", None, [], None), config_from_args("quick", None, [], None)
    assert medium.data is quick.data is None
    assert (quick.model.prior, quick.model.prior_friction) == ("rigid", 0.25)
    assert medium.model == dataclasses.replace(quick.model, prior_friction=0.48)
    assert (medium.epochs, medium.samples_per_scene, medium.validation_scenes, medium.loss) == (10, 8, 2, quick.loss)
    with pytest.raises(ValueError, match="unknown TrainConfig field"):
        config_from_args("quick", None, ["embedded_data=medium"], None)


def test_cli_errors_are_one_line_with_exit_code_2(capsys):
    from warpgs.train.__main__ import main

    with pytest.raises(SystemExit) as e:
        main(["--set", "epochs=abc"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0 and "epochs" in err and "Traceback" not in err


def test_released_position_loss_is_300_times_the_metre_mean():
    # Hand-computed: one Gaussian 1 cm off in x only, 2 cm off in y (inside every Huber's quadratic zone).
    x, target = torch.tensor([[0.01, 0.02, 0.0]]), torch.zeros(1, 3)
    released = position_loss(x, target, LossConfig())  # 10x positions, delta 0.5, summed over xyz
    assert torch.allclose(released, torch.tensor([0.5 * (0.1 ** 2 + 0.2 ** 2)]))
    metre_mean = position_loss(x, target, LossConfig(position_scale=1.0, huber_delta=0.05, position_sum_xyz=False))
    assert torch.allclose(metre_mean, torch.tensor([0.5 * (0.01 ** 2 + 0.02 ** 2) / 3]))
    assert torch.allclose(released, 300 * metre_mean)
    far = position_loss(torch.tensor([[1.0, 0.0, 0.0]]), target, LossConfig())  # linear zone: 0.5 (10 - 0.25)
    assert torch.allclose(far, torch.tensor([0.5 * (10.0 - 0.25)]))


def test_lr_schedule_warms_up_then_steps_down_as_released():
    opt = OptimizerConfig()  # released: 2 epochs of linear warm-up, x0.1 after epochs 25 and 47 of 50
    per_epoch = 10
    lr = [lr_factor(step, per_epoch, 50, opt) for step in range(50 * per_epoch)]
    assert lr[0] == pytest.approx(1 / 20) and lr[10] == pytest.approx(1 / 20 + (19 / 20) * 10 / 20)
    assert lr[20] == pytest.approx(1.0) and lr[249] == pytest.approx(1.0)  # epoch 25 (index 24) still full
    assert lr[250] == pytest.approx(0.1) and lr[469] == pytest.approx(0.1)
    assert lr[470] == pytest.approx(0.01) and lr[-1] == pytest.approx(0.01)
    assert lr_factor(0, per_epoch, 50, OptimizerConfig(warmup_epochs=0.0)) == 1.0
    cfg = build(TrainConfig, PRESETS["paper"])
    assert cfg.optimizer.name == "adamw" and cfg.optimizer.weight_decay == 0.0 and cfg.rotation_augmentation


def test_run_folder_is_not_clobbered_and_resume_logs_no_step_twice(tiny_root, tmp_path):
    run = tmp_path / "r"
    cfg = tiny_config(tiny_root, validation_scenes=0)
    train(cfg, run, stop_after_steps=3, progress=False)  # epoch 1 checkpointed, then killed in epoch 2
    before = (run / "checkpoint.pt").read_bytes()
    with pytest.raises(ValueError, match="holds a checkpoint; pass --resume"):
        train(cfg, run, progress=False)
    assert (run / "checkpoint.pt").read_bytes() == before
    with pytest.raises(ValueError, match="root"):  # a bad --data fails before the folder is touched
        train(dataclasses.replace(cfg, data=str(tmp_path / "nowhere")), run, resume=True, progress=False)
    assert json.loads((run / "config.json").read_text())["data"] == str(tiny_root)
    train(cfg, run, resume=True, progress=False)
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()
             if "event" not in json.loads(line)]
    assert steps == [1, 2, 3, 4]
    train(cfg, run, overwrite=True, progress=False)
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()
             if "event" not in json.loads(line)]
    assert steps == [1, 2, 3, 4]


def test_resume_drops_a_metrics_line_cut_short_and_refuses_a_bad_one_before_the_last(tiny_root, tmp_path):
    # A call killed while appending a record leaves half a line at the end: the run goes on without it.
    run = tmp_path / "r"
    cfg = tiny_config(tiny_root, validation_scenes=0)
    train(cfg, run, stop_after_steps=3, progress=False)
    log = run / "metrics.jsonl"
    good = log.read_text()
    log.write_text(good + '{"epoch": 1, "step": 4, "lo')
    assert plot_learning_curve(run) is not None  # every reader of the log takes it as it is
    train(cfg, run, resume=True, progress=False)
    lines = log.read_text().splitlines()
    assert [json.loads(line)["step"] for line in lines if "event" not in json.loads(line)] == [1, 2, 3, 4]
    log.write_text('{"step": 1, "lo\n' + good)
    with pytest.raises(ValueError, match=r"line 1 of .*metrics.jsonl is not JSON"):
        train(cfg, run, resume=True, progress=False)


def test_validation_every_epoch_and_learning_curve(tmp_path, tiny_root):
    root = tmp_path / "data"
    for number in ("00000", "00001"):
        shutil.copytree(tiny_root / "bowling" / "train" / "scene_00000", root / "bowling" / "train" / f"scene_{number}")
    cfg = tiny_config(root, validation_scenes=1, hard_example_mining=False)
    train(cfg, tmp_path / "run", progress=False)
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    validation = [r for r in records if r.get("event") == "validation"]
    assert [r["epoch"] for r in validation] == [0, 1]
    assert {"CD", "delta_avg", "diverged"} == set(validation[0]["scenarios"]["bowling"])
    # Every record says when it was written, and an epoch's end how long its scoring and validation took.
    times = [r["time"] for r in records]
    assert times == sorted(times) and all(r["validation_s"] >= 0 for r in validation)
    assert all(r["scoring_s"] >= 0 for r in records if r.get("event") == "epoch_end")
    refs = next(r for r in records if r.get("event") == "reference_validation")["references"]["bowling"]
    assert {"stay still", "constant velocity"} <= set(refs)
    assert (tmp_path / "run" / "learning_curve.png").stat().st_size > 0
    assert plot_learning_curve(tmp_path / "run") is not None


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("architecture", ["warpgs", "gs_dynamics"])
def test_training_on_cuda_matches_cpu(tmp_path, fixture_scene, architecture):
    # The vendored fixture scene as training data (generating scenes needs Warp's CPU compiler); reading
    # it denoises the ids with CPU kernels too, so a Warp build without that compiler cannot run this.
    import warp as wp

    if not wp.is_cpu_available():
        pytest.skip("Warp was built without its CPU compiler (warp-clang): the scene reader's kernels cannot run")
    root = tmp_path / "data"
    shutil.copytree(fixture_scene, root / "bowling" / "train" / "scene_00000")
    cfg = tiny_config(root, device="cuda", epochs=1, samples_per_scene=2, model={"architecture": architecture})
    ds = SceneDataset(root, "bowling", "train", cfg.future)
    samples = [ds[i] for i in range(2)]
    torch.manual_seed(0)
    model = wg.DynamicsModel(cfg.model)
    with torch.no_grad():
        cpu = batch_loss(model, samples, cfg)
        gpu = batch_loss(model.to("cuda"), [_sample_to(s, torch.device("cuda")) for s in samples], cfg)
    torch.testing.assert_close(gpu.cpu(), cpu, rtol=1e-3, atol=1e-5)
    trained = train(cfg, tmp_path / "run", progress=False)
    assert next(trained.parameters()).is_cuda and trained.config.architecture == architecture
    assert all(torch.isfinite(p).all() for p in trained.parameters())


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_spawned_run_long_loader_workers_on_cuda_change_nothing(tmp_path, fixture_scene):
    # On CUDA the workers are spawned, kept over the epochs and hard-example scoring, and see no GPU.
    import warp as wp

    if not wp.is_cpu_available():
        pytest.skip("Warp was built without its CPU compiler (warp-clang): the scene reader's kernels cannot run")
    root = tmp_path / "data"
    shutil.copytree(fixture_scene, root / "bowling" / "train" / "scene_00000")
    cfg = tiny_config(root, device="cuda", epochs=2, samples_per_scene=2)
    alone = train(cfg, tmp_path / "alone", progress=False)
    before = {p.pid for p in mp.active_children()}
    workers = train(dataclasses.replace(cfg, loader_workers=2), tmp_path / "workers", progress=False)
    assert {p.pid for p in mp.active_children()} <= before  # the run's workers stopped with it
    for (name, a), b in zip(alone.state_dict().items(), workers.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-5, msg=name)  # CUDA atomics: sums in any order


def test_paper_preset_per_scenario_on_the_released_layout_from_the_command_line(fixture_scene, tmp_path, capsys):
    from warpgs.eval.__main__ import main as eval_main
    from warpgs.train.__main__ import main as train_main

    root = tmp_path / "release"  # the vendored scene, numbered from video frame 35 as released
    for split in ("train", "test"):
        shutil.copytree(fixture_scene, root / "bowling" / split / "scene_00000")
    shutil.copytree(fixture_scene, root / "bowling" / "train" / "scene_00013")  # excluded by the paper: skipped
    run = tmp_path / "run"
    small = ["epochs=1", "samples_per_scene=1", "batch_size=1", "validation_scenes=0", "hard_example_mining=false",
             "loader_workers=2",
             "model.widths=[8,16,16]", "model.head_hidden=[16]", "device=cpu"]
    train_main(["--preset", "paper", "--scenario", "bowling", "--data", str(root), "--run", str(run)]
               + [arg for pair in small for arg in ("--set", pair)])
    out = capsys.readouterr().out
    assert "skipped 1 scene(s) the paper excluded" in out and "## bowling (1 test scenes)" in out
    config = json.loads((run / "config.json").read_text())
    assert config["scenarios"] == ["bowling"] and config["model"]["block"] == "bottleneck"
    assert config["optimizer"]["name"] == "adamw" and config["loss"]["position_scale"] == 10.0
    eval_main(["--run", str(run), "--reuse"])
    assert "warpgs (trained)" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        eval_main(["--run", str(tmp_path / "nowhere")])
    assert e.value.code == 2


def test_spawned_loader_workers_read_the_windows_the_loop_reads(tiny_root):
    # Training on CUDA spawns the workers (a forked one inherits Warp's CUDA context): the datasets must
    # survive pickling and give the same samples. The device only picks the start method here.
    ds = SceneDataset(tiny_root, "bowling", "train", 2)
    keys = [(0, [0, 3]), (0, [2])]
    alone = list(_WindowReader([ds], 0, torch.device("cpu")).read(keys))
    spawned = _WindowReader([ds], 2, torch.device("cuda"))
    try:
        assert spawned.loader.multiprocessing_context.get_start_method() == "spawn"
        batches = list(spawned.read(keys))
    finally:
        spawned.close()
    assert [len(b) for b in batches] == [2, 1]
    for a_batch, b_batch in zip(alone, batches):
        for a, b in zip(a_batch, b_batch):
            assert (a.scene, a.start) == (b.scene, b.start)
            torch.testing.assert_close(a.positions, b.positions, rtol=0, atol=0)


def test_loader_workers_last_the_run_and_read_each_pass_they_are_given(tiny_root):
    # One set of workers for the run: a pass left unfinished (the loop stopping at the epoch's last
    # batch, a zip ending first) does not hold up the next, which reads its own keys; close() stops them.
    ds = SceneDataset(tiny_root, "bowling", "train", 2)
    before = {p.pid for p in mp.active_children()}
    reader = _WindowReader([ds], 2, torch.device("cpu"))
    try:
        first = next(reader.read([(0, [1]), (0, [0, 2]), (0, [3])]))
        assert [s.start for s in first] == [ds.windows[1][1]]
        workers = {p.pid for p in mp.active_children()} - before
        assert len(workers) == 2
        second = list(reader.read([(0, [2, 0])]))
        assert len(second) == 1 and [(s.scene, s.start) for s in second[0]] == [
            (ds.scenes[i].name, start) for i, start in (ds.windows[2], ds.windows[0])]
        assert {p.pid for p in mp.active_children()} - before == workers  # the same two processes
    finally:
        reader.close()
    assert not {p.pid for p in mp.active_children()} & workers


class _WorkerGpuProbe:
    """A dataset whose items say what a loader worker sees of the GPUs."""

    def __getitem__(self, _window: int) -> tuple:
        return os.environ.get("CUDA_VISIBLE_DEVICES"), torch.cuda.is_available()


def test_a_spawned_loader_worker_sees_no_gpu(monkeypatch):
    # It reads on the CPU; workers holding CUDA contexts are the suspects of the H200's slow epoch ends.
    # The device only picks the start method here.
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0")
    reader = _WindowReader([_WorkerGpuProbe()], 1, torch.device("cuda"))
    try:
        assert list(reader.read([(0, [0])])) == [[("", False)]]
    finally:
        reader.close()


def test_the_loader_workers_leave_the_run_s_random_numbers_alone(tiny_root, tmp_path):
    # random_point pooling draws from torch's global RNG while training: neither the worker count nor a
    # stop in the middle of an epoch may shift those draws (a loader iterator draws its workers' seed).
    cfg = tiny_config(tiny_root, samples_per_scene=6, hard_example_mining=False,
                      model={"widths": [8, 16, 16], "k": 8, "pooling": "random_point"})
    alone = train(cfg, tmp_path / "alone", progress=False)
    workers = train(dataclasses.replace(cfg, loader_workers=2), tmp_path / "workers", progress=False)
    split = tmp_path / "split"
    train(cfg, split, progress=False, stop_after_minutes=1e-9)
    while not (split / "model.pt").exists():
        train(cfg, split, resume=True, progress=False, stop_after_minutes=1e-9)
    resumed = wg.DynamicsModel.load(split / "model.pt")
    for (name, a), b, c in zip(alone.state_dict().items(), workers.state_dict().values(),
                               resumed.state_dict().values()):
        assert torch.equal(a, b) and torch.equal(a, c), name


def test_the_loader_benchmark_times_every_loader():
    bench = Path(__file__).resolve().parents[1] / "benchmarks" / "loader.py"
    done = subprocess.run([sys.executable, str(bench), "--device", "cpu", "--workers", "1", "--scenes", "1",
                           "--batch", "2", "--passes", "2"], capture_output=True, text=True, timeout=600,
                          cwd=bench.parent)
    assert done.returncode == 0, done.stderr[-3000:]
    rows = [line for line in done.stdout.splitlines() if line.startswith("| ") and "[s]" not in line]
    assert [r.split(" | ")[0][2:] for r in rows] == ["run-long workers (warpgs.train)",
                                                     "workers every pass, GPUs hidden",
                                                     "workers every pass, GPUs visible to them"]
    assert all(float(v) >= 0 for r in rows for v in r.strip("| ").split(" | ")[1:])


def test_loader_workers_and_batched_mining_change_nothing(tiny_root, tmp_path):
    # Windows read by two worker processes, and hard-example scores taken batch_size at a time, give the
    # run of the loop reading every window itself.
    alone = train(tiny_config(tiny_root), tmp_path / "alone", progress=False)
    workers = train(tiny_config(tiny_root, loader_workers=2), tmp_path / "workers", progress=False)
    for (name, a), b in zip(alone.state_dict().items(), workers.state_dict().values()):
        assert torch.equal(a, b), name


def _blob(centre, n=20, radius=0.02, seed=0):
    rng = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=rng)
    return torch.tensor(centre) + radius * d / d.norm(dim=1, keepdim=True)


def test_contact_groups_join_objects_that_come_near_or_could_touch_between_frames():
    from warpgs.train.loss import CONTACT_GAP_M, contact_groups

    a, b, c = _blob((0.0, 0.0, 0.02)), _blob((0.05, 0.0, 0.02)), _blob((0.5, 0.0, 0.02))
    ids = torch.arange(3).repeat_interleave(20)
    still = torch.stack([torch.cat([a, b, c])] * 4)
    assert contact_groups(still, ids) == [[0, 1], [2]]  # a and b 1 cm apart, c 46 cm away
    # c 12 cm from b at every frame, but moving 10 cm a frame: it may have touched b between two frames.
    far = torch.cat([a, b, _blob((0.13, 0.0, 0.02))])
    moving = torch.stack([far + torch.tensor([0.1 * (f % 2), 0.0, 0.0]) * (ids == 2)[:, None] for f in range(4)])
    assert contact_groups(moving, ids) == [[0, 1, 2]]
    assert contact_groups(torch.stack([far] * 4), ids) == [[0, 1], [2]]  # the same, still: 8 cm > the gap
    assert CONTACT_GAP_M < 0.08
    # ids need not be contiguous; groups are ordered by their first id.
    assert contact_groups(still, torch.tensor([5, 2, 9]).repeat_interleave(20)) == [[2, 5], [9]]
    with pytest.raises(ValueError, match="positions, object_ids"):
        contact_groups(still[0], ids)


def _window(ids, soft=False):
    n = len(ids)
    means = torch.cat([_blob((0.3 * o, 0.0, 0.02), n=int((ids == o).sum()), seed=o) for o in ids.unique().tolist()])
    object_ids = torch.nn.functional.one_hot(ids).float() * 0.9 + 0.1 / (int(ids.max()) + 1) if soft else ids
    g = wg.Gaussians(means, torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1), torch.full((n, 3), -4.0), torch.zeros(n),
                     torch.zeros(n, 1, 3), object_ids=object_ids)
    positions = torch.stack([means + torch.tensor([0.01 * f, 0, 0]) for f in range(6)])
    quats = g.quats.expand(6, n, 4).clone()
    return Sample("s", 0, g, positions, quats, torch.zeros(3, 2, 4, 4, 3, dtype=torch.uint8),
                          torch.zeros(3, 2, 4, 4, dtype=torch.int64), None)


def test_isolate_contact_group_keeps_one_group_exactly_and_renumbers_it():
    from warpgs.train.loss import isolate_contact_group

    ids = torch.tensor([0] * 5 + [1] * 7 + [2] * 4)  # three objects 30 cm apart: three groups
    s = _window(ids)
    last = isolate_contact_group(s, 0.9)
    assert torch.equal(last.positions, s.positions[:, ids == 2]) and torch.equal(last.quats, s.quats[:, ids == 2])
    assert torch.equal(last.gaussians.means, s.gaussians.means[ids == 2])
    assert torch.equal(last.gaussians.object_ids, torch.zeros(4, dtype=torch.int64))
    assert last.images is None and last.labels is None  # they show the removed objects
    assert torch.equal(isolate_contact_group(s, 0.5).positions, s.positions[:, ids == 1])
    soft = isolate_contact_group(_window(ids, soft=True), 0.0)
    assert soft.gaussians.object_ids.shape == (5, 1) and torch.allclose(soft.gaussians.object_ids, torch.ones(5, 1))
    one = _window(torch.zeros(6, dtype=torch.int64))
    assert isolate_contact_group(one, 0.7) is one
    with pytest.raises(ValueError, match="choice"):
        isolate_contact_group(s, 1.0)


def test_an_object_out_of_reach_changes_nothing_in_the_simulation():
    """isolate_contact_group's premise: rigid bodies act on each other only by touching."""
    import numpy as np

    from warpgs.data.simulate import SimObject, SimScene, body_poses, simulate

    def ball():
        return SimObject("ball", (0.035,), 0.3, 0.5, (0.5, 0.5, 0.5), (0.0, 0.0, 0.035), (1.2, 0.0, 0.0),
                         (0.0, 1.2 / 0.035, 0.0))

    pin = SimObject("pin", (0.02, 0.04), 0.05, 0.5, (0.9, 0.9, 0.9), (0.0, 0.4, 0.06))
    alone = [body_poses(s.body_q.numpy())[0] for _, _, s in simulate(SimScene("bowling", 0, [ball()], 0.5), 8)]
    beside = [body_poses(s.body_q.numpy())[0]
              for _, _, s in simulate(SimScene("bowling", 0, [ball(), pin], 0.5), 8)]
    assert np.abs(np.array(alone) - np.array(beside)).max() < 1e-6


def test_isolation_needs_a_loss_without_rendering_and_a_share():
    with pytest.raises(ValueError, match="isolation: 0.5 needs loss.lambda_rend = 0"):
        build(TrainConfig, {"isolation": 0.5})
    with pytest.raises(ValueError, match=r"isolation: expected a share of windows in \[0, 1\]"):
        build(TrainConfig, {"isolation": 1.5, "loss": {"lambda_rend": 0.0}})


def test_a_run_with_isolated_windows_trains_and_resumes_exactly(tiny_root, tmp_path):
    cfg = tiny_config(tiny_root, isolation=1.0, loss={"lambda_rend": 0.0})
    full = train(cfg, tmp_path / "full", progress=False)
    train(cfg, tmp_path / "cut", stop_after_steps=3, progress=False)
    resumed = train(cfg, tmp_path / "cut", resume=True, progress=False)
    for (name, a), b in zip(full.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), name
    plain = train(tiny_config(tiny_root, loss={"lambda_rend": 0.0}), tmp_path / "plain", progress=False)
    assert any(not torch.equal(a, b) for a, b in zip(full.state_dict().values(), plain.state_dict().values()))


def test_a_rotated_sample_keeps_its_dtype_and_device(tiny_root):
    """The rotation augmentation runs where the sample lies (on the training device, after the copy)."""
    from warpgs.train.loss import rotate_sample

    s = SceneDataset(tiny_root, "bowling", "train", future=1)[0]
    s64 = dataclasses.replace(s, positions=s.positions.double(), quats=s.quats.double())
    turned = rotate_sample(s64, 0.5)
    assert turned.positions.dtype == torch.float64 and turned.quats.dtype == torch.float64
    one = rotate_sample(s, 0.5)
    assert torch.allclose(turned.positions.float(), one.positions, atol=1e-6)
    # A quarter turn about z maps (x, y) to (-y, x), and the cameras see the same pixels.
    quarter = rotate_sample(s, math.pi / 2)
    assert torch.allclose(quarter.positions[..., 0], -s.positions[..., 1], atol=1e-6)
    assert torch.allclose(quarter.positions[..., 1], s.positions[..., 0], atol=1e-6)


def test_a_run_begun_before_a_field_was_added_resumes(tiny_root, tmp_path):
    """A field a later tree added, at its default, does not stop an older run from resuming; the run then
    goes on exactly, and its config.json gains the field. At another value it is refused by name."""
    from warpgs.formats.checkpoint import config_hash, load_checkpoint, save_checkpoint
    from warpgs.train.loop import _resumable_config

    cfg = tiny_config(tiny_root)
    full = train(cfg, tmp_path / "full", progress=False)
    old = tmp_path / "old"
    train(cfg, old, stop_after_steps=3, progress=False)
    # What an older tree wrote: config.json without two fields (one nested), its checkpoint's hash of that.
    config = json.loads((old / "config.json").read_text())
    del config["isolation"], config["model"]["prior_friction"]
    (old / "config.json").write_text(json.dumps(config))
    state = torch.load(old / "checkpoint.pt", weights_only=True)
    older = config_hash(_resumable_config(config))
    save_checkpoint(old / "checkpoint.pt", {k: v for k, v in state.items() if k not in ("config_hash", "checksum")},
                    older)
    load_checkpoint(old / "checkpoint.pt", older)
    with pytest.raises(ValueError, match="isolation"):
        train(dataclasses.replace(cfg, isolation=0.5, loss=dataclasses.replace(cfg.loss, lambda_rend=0.0)), old,
              resume=True, progress=False)
    resumed = train(cfg, old, resume=True, progress=False)
    for (name, a), b in zip(full.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), name
    saved = json.loads((old / "config.json").read_text())
    assert saved["isolation"] == 0.0 and "prior_friction" in saved["model"]


def test_the_learning_curve_rings_the_epochs_that_diverged(tmp_path):
    def run_with(diverged):
        run = tmp_path / ("diverged" if diverged else "clean")
        run.mkdir()
        rows = [{"epoch": e, "step": e + 1, "loss": 0.5 / (e + 1)} for e in range(3)]
        rows += [{"epoch": e, "step": e + 1, "event": "validation",
                  "scenarios": {"bowling": {"CD": 10.0 - e, "delta_avg": 50.0 + e,
                                            "diverged": ["scene_00001"] if diverged and e == 1 else []}}}
                 for e in range(3)]
        (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        return plot_learning_curve(run).read_bytes()

    assert run_with(True) != run_with(False)
