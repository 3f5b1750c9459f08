"""An unlucky user's cases: two processes in one folder, a killed build, odd values in files, a full disk,
every command's errors in one line, waits that say what they do."""

import errno
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import FIXTURE_ROOT, make_fixture_run
from test_train import tiny_config, tiny_root  # noqa: F401  (the module-scoped dataset fixture)

import warpgs as wg
from warpgs.data import SceneDataset, scene_folders
from warpgs.data.generate import generate_dataset
from warpgs.data.scene import UNKNOWN_SEG_MAX_SHARE, UNKNOWN_SEG_MIN_PIXELS, Scene
from warpgs.train import train
from warpgs.utils.locks import LOCK_NAME, FolderInUse, hold_folder

ROOT = Path(__file__).resolve().parents[1]


def _one_line_exit(capsys, main, argv) -> str:
    """Run a command's ``main``; it must exit 2 with its last stderr line ``prog: error: ...`` the only
    error line (progress bars may come before it)."""
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert ": error: " in err[-1] and sum(": error: " in line for line in err) == 1, err
    assert "Traceback" not in "\n".join(err)
    return err[-1]


# -- 1. one owner per folder ---------------------------------------------------------------------------
def test_a_second_holder_is_refused_with_the_holders_pid_and_the_lock_dies_with_its_process(tmp_path):
    run = tmp_path / "run"
    with hold_folder(run, "--run"):
        with pytest.raises(FolderInUse, match=rf"--run: .*run is in use by process {os.getpid()}"):
            with hold_folder(run, "--run"):
                pass
    # Another process holds it, then dies by SIGKILL: the OS drops the lock, nothing is stale.
    child = subprocess.Popen([sys.executable, "-c", f"""
import sys, time
sys.path.insert(0, {str(ROOT)!r})
from warpgs.utils.locks import hold_folder
with hold_folder({str(run)!r}, "--run"):
    print("held", flush=True)
    time.sleep(60)
"""], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "held"
        with pytest.raises(FolderInUse, match=f"in use by process {child.pid}"):
            with hold_folder(run, "--run"):
                pass
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    with hold_folder(run, "--run"):
        pass


def test_a_refused_new_folder_is_not_left_behind(tmp_path):
    with pytest.raises(ValueError, match="boom"):
        with hold_folder(tmp_path / "new", "--run"):
            raise ValueError("boom")
    assert not (tmp_path / "new").exists()


def test_two_trainings_into_one_run_folder_cannot_mix(tiny_root, tmp_path):  # noqa: F811
    run = tmp_path / "run"
    cfg = tiny_config(tiny_root, epochs=1)
    with hold_folder(run, "--run"):  # the first training, still running
        with pytest.raises(FolderInUse, match="in use by process"):
            train(cfg, run, progress=False)
        assert [p.name for p in run.iterdir()] == [LOCK_NAME]  # the second read and wrote nothing
    train(cfg, run, progress=False)
    checkpoint = (run / "checkpoint.pt").read_bytes()
    with hold_folder(run, "--run"):
        with pytest.raises(FolderInUse):
            train(cfg, run, progress=False, overwrite=True)
    assert (run / "checkpoint.pt").read_bytes() == checkpoint and (run / "model.pt").is_file()


# -- 2. builds that clean up after themselves ----------------------------------------------------------
def test_a_killed_builds_temp_folder_is_never_read_and_the_next_build_removes_it(tiny_root, tmp_path):  # noqa: F811
    root = tmp_path / "data"
    shutil.copytree(tiny_root, root)
    split = root / "bowling" / "train"
    (scene,) = scene_folders(split)
    stale = split / f"{scene.name}.tmp-999999"  # what a SIGKILL'd build leaves
    shutil.copytree(scene, stale)
    (split / "scene_notes").mkdir()  # not a scene_<digits> folder either
    assert scene_folders(split) == [scene]
    assert [s.name for s in SceneDataset(root, "bowling", "train", verbose=False).scenes] == [scene.name]
    generate_dataset(root, "bowling", "train", scenes=1, seed=5, width=64, height=48, num_frames=8,
                     gaussians_per_object=60, progress=False)
    assert not stale.exists() and scene.is_dir()


def test_a_complete_data_root_is_read_without_its_lock_and_a_second_build_is_refused(tmp_path, monkeypatch):
    from warpgs.data.generate import generate_benchmark

    spec = {"name": "tiny-v1", "seed": 3, "rig": "table4", "width": 32, "height": 24, "num_frames": 4,
            "gaussians_per_object": 20, "clean": False, "compress": False, "scenes": {"bowling": {"test": 1}}}
    root = tmp_path / "data"
    (scene,) = generate_benchmark(root, spec, progress=False)
    with hold_folder(root, "data root"):  # a build of another scenario, say, in progress
        assert generate_benchmark(root, spec, progress=False) == [scene]  # complete: read, not locked
        bigger = {**spec, "scenes": {"bowling": {"test": 2}}, "name": "tiny-v1"}
        with pytest.raises(FolderInUse, match="data root: .* is in use by process"):
            generate_benchmark(root, bigger, progress=False)


def test_a_failed_scene_leaves_no_temp_folder(tmp_path, monkeypatch):
    import warpgs.data.generate as generate

    def full_disk(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", "gs/00035/params_coarse.npz")

    monkeypatch.setattr(generate.SceneFiles, "write_gaussians", full_disk)
    with pytest.raises(OSError, match="No space left"):
        generate_dataset(tmp_path, "bowling", "train", scenes=1, seed=5, width=32, height=24, num_frames=4,
                         gaussians_per_object=20, progress=False)
    assert list((tmp_path / "bowling" / "train").iterdir()) == []


# -- 3. values in range --------------------------------------------------------------------------------
@pytest.mark.parametrize("field, value, match", [
    ("log_scales", 60.0, "log_scales: values in"), ("log_scales", -60.0, "log_scales: values in"),
    ("logit_opacities", 1e4, "logit_opacities: "),
])
def test_absurd_scales_and_opacities_are_refused_naming_the_file(tmp_path, field, value, match):
    g = wg.Gaussians(torch.zeros(4, 3), torch.tensor([[1.0, 0, 0, 0]]).repeat(4, 1), torch.full((4, 3), -4.0),
                     torch.zeros(4), torch.zeros(4, 1, 3))
    values = {name: getattr(g, name).clone() for name in ("means", "quats", "log_scales", "logit_opacities", "sh")}
    values[field].fill_(value)
    wg.Gaussians(**values)  # a fit in progress may pass through such values: only files are refused
    path = tmp_path / "params_coarse.npz"
    arrays = {key: values[name][None].numpy() for key, name in (("means3D", "means"), ("unnorm_rotations", "quats"),
                                                                ("log_scales", "log_scales"))}
    np.savez(path, **arrays, logit_opacities=values["logit_opacities"][None, :, None].numpy(),
             shs=np.zeros((1, 4, 16, 3), np.float32), rgb_colors=np.zeros((1, 4, 3), np.float32))
    with pytest.raises(ValueError, match=f"{path}: {match}"):
        wg.Gaussians.load(path)


def test_seg_colours_no_object_has_are_reported_once_and_refused_past_the_share(tmp_path):
    import cv2

    scene_dir = tmp_path / "scene_00000"
    shutil.copytree(FIXTURE_ROOT / "bowling" / "test" / "scene_00000", scene_dir)
    scene = Scene(scene_dir)
    first = scene.seg_files[0][0]
    seg = cv2.imread(str(first), cv2.IMREAD_UNCHANGED)
    foreground = np.argwhere(seg.reshape(-1, seg.shape[-1]).any(1))[:, 0]
    odd = seg.reshape(-1, seg.shape[-1]).copy()
    odd[foreground[:3]] = (1, 2, 3)  # three anti-aliased edge pixels
    cv2.imwrite(str(first), odd.reshape(seg.shape))
    with pytest.warns(UserWarning, match=r"\b3 of .* non-black seg pixels have colours no object has"):
        scene.labels(0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        scene.labels(0)  # reported once a scene
    many = max(int(UNKNOWN_SEG_MAX_SHARE * len(foreground)), UNKNOWN_SEG_MIN_PIXELS) + 1
    odd[foreground[:many]] = (1, 2, 3)
    cv2.imwrite(str(first), odd.reshape(seg.shape))
    with pytest.raises(ValueError, match=f"{first}: {many} of its {len(foreground)} non-black pixels"):
        Scene(scene_dir).labels(0)


# -- 4. every command's errors in one line --------------------------------------------------------------
def test_export_errors_are_one_line(tmp_path, capsys):
    from warpgs.export.__main__ import main

    run = make_fixture_run(tmp_path / "run")
    base = ["--run", str(run), "--scene", "scene_00000"]
    assert "--steps: expected an int >= 1" in _one_line_exit(capsys, main, base + ["--out", str(tmp_path / "a.usd"),
                                                                                   "--steps", "0"])
    assert "--out: " in _one_line_exit(capsys, main, base + ["--out", str(tmp_path / "a.txt")])
    assert "scene: no 'scene_77777'" in _one_line_exit(
        capsys, main, ["--run", str(run), "--scene", "scene_77777", "--out", str(tmp_path / "a.usd")])
    blocked = tmp_path / "file"
    blocked.write_text("")
    line = _one_line_exit(capsys, main, base + ["--out", str(blocked / "a.usd"), "--steps", "2"])
    assert "[Errno" in line and str(blocked) in line  # a folder that cannot be made: the OSError in one line
    with pytest.raises(OSError):  # --debug: the traceback
        main(base + ["--out", str(blocked / "a.usd"), "--steps", "2", "--debug"])


def test_export_past_the_scenes_frames_says_so(tmp_path, capsys):
    from warpgs.export.__main__ import main

    run = make_fixture_run(tmp_path / "run")
    main(["--run", str(run), "--scene", "scene_00000", "--out", str(tmp_path / "a.usda"), "--steps", "30"])
    out = capsys.readouterr().out
    assert "runs 10 frames past the last of scene_00000's 23 frames" in out


def test_view_on_a_port_in_use_is_one_line(tmp_path, capsys):
    from warpgs.view.__main__ import main

    run = make_fixture_run(tmp_path / "run")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        line = _one_line_exit(capsys, main, ["--run", str(run), "--port", str(port), "--no-browser"])
    assert f"--port: cannot listen on 127.0.0.1:{port}" in line


def test_eval_into_a_folder_that_cannot_be_written_is_one_line(tmp_path, capsys):
    from warpgs.eval.__main__ import main

    model = tmp_path / "model.pt"
    wg.DynamicsModel(wg.ModelConfig(widths=[8, 16, 16], k=8)).save(model)
    blocked = tmp_path / "file"
    blocked.write_text("")
    line = _one_line_exit(capsys, main, ["--checkpoint", str(model), "--data", str(FIXTURE_ROOT), "--scenario",
                                         "bowling", "--out-dir", str(blocked / "eval"), "--metrics-only",
                                         "--references", "none"])
    assert "Not a directory" in line


def test_a_full_disk_while_training_is_one_line_and_keeps_the_last_checkpoint(tiny_root, tmp_path, capsys,  # noqa: F811
                                                                              monkeypatch):
    import warpgs.formats.checkpoint
    from warpgs.train.__main__ import main

    run = tmp_path / "run"
    config = tmp_path / "config.json"
    config.write_text(json.dumps({"batch_size": 2, "epochs": 2, "samples_per_scene": 4, "evaluate": False,
                                  "validation_scenes": 0,
                                  "model": {"widths": [8, 16, 16], "k": 8}}))
    args = ["--config", str(config), "--data", str(tiny_root), "--scenario", "bowling", "--run", str(run)]
    main(args + ["--set", "epochs=1"])
    before = (run / "checkpoint.pt").read_bytes()
    real = torch.save

    def full_disk(obj, f, *a, **k):
        real(obj, f, *a, **k)
        raise RuntimeError("[enforce fail at inline_container.cc:626] . unexpected pos 1024 vs 960\n"
                           "PytorchStreamWriter failed writing file data/3: file write failed")

    monkeypatch.setattr(warpgs.formats.checkpoint.torch, "save", full_disk)
    line = _one_line_exit(capsys, main, args + ["--resume"])
    assert "PytorchStreamWriter failed writing file" in line
    assert (run / "checkpoint.pt").read_bytes() == before


@pytest.mark.parametrize("bug", [RuntimeError("an internal error"), KeyError("data"), AttributeError("x")])
def test_a_bug_keeps_its_traceback(monkeypatch, bug):
    import warpgs.export.__main__ as export_main

    def broken(a):
        raise bug

    monkeypatch.setattr(export_main, "_export", broken)
    with pytest.raises(type(bug)):
        export_main.main(["--run", "r", "--scene", "s", "--out", "o.usd"])


def test_a_hand_edited_run_config_and_an_odd_port_are_one_line(tmp_path, capsys):
    from warpgs.export.__main__ import main as export_main
    from warpgs.view.__main__ import main as view_main

    run = make_fixture_run(tmp_path / "run")
    (run / "config.json").write_text(json.dumps({"scenarios": ["bowling"]}))
    assert "expected a run's resolved configuration" in _one_line_exit(
        capsys, export_main, ["--run", str(run), "--scene", "scene_00000", "--out", str(tmp_path / "a.usd")])
    assert "--port: expected a port in 0..65535" in _one_line_exit(
        capsys, view_main, ["--run", str(run), "--port", "70000", "--no-browser"])


@pytest.mark.parametrize("command", ["warpgs.train", "warpgs.eval", "warpgs.export", "warpgs.view", "warpgs.study",
                                     "warpgs.prepare", "warpgs.data.generate"])
def test_every_command_has_debug(command):
    out = subprocess.run([sys.executable, "-m", command, "--help"], capture_output=True, text=True, cwd=ROOT,
                         timeout=120)
    assert out.returncode == 0 and "--debug" in out.stdout, out.stderr


# -- 5. waits a user can see and shorten ---------------------------------------------------------------
def test_eval_metrics_only_without_references_renders_nothing(tmp_path, capsys):
    from warpgs.eval.__main__ import main

    run = make_fixture_run(tmp_path / "run")
    main(["--run", str(run), "--metrics-only", "--references", "none"])
    assert not (run / "eval.json").exists()  # a full evaluation's file is never replaced by one without PSNR
    report = json.loads((run / "eval_metrics.json").read_text())["bowling"]
    assert list(report) == ["warpgs (trained)"] and report["warpgs (trained)"]["PSNR"] is None
    assert report["warpgs (trained)"]["CD"] > 0 and not (run / "videos").exists()
    main(["--run", str(run), "--no-videos", "--references", "stay still"])
    report = json.loads((run / "eval.json").read_text())["bowling"]
    assert list(report) == ["warpgs (trained)", "stay still"] and report["stay still"]["PSNR"] > 0
    assert not (run / "videos").exists()
    err = capsys.readouterr().err
    assert "bowling: warpgs" in err and "bowling: stay still" in err  # every phase under a progress bar
    assert "references: unknown ['sometimes']" in _one_line_exit(capsys, main, ["--run", str(run), "--references",
                                                                                "stay still,sometimes"])


def test_a_diverging_model_is_scored_and_named_not_a_crash_of_the_evaluation(tmp_path):
    """A model that throws a scene out of the world (seen: a model trained at 2000 Gaussians an object on
    scenes of 100) gets its scores and a named scene, where it used to stop the evaluation in the voxel
    pooling of the next step."""
    from warpgs.baselines import REFERENCE_PREDICTORS
    from warpgs.eval import evaluate_predictor
    from warpgs.model import RolloutDiverged

    still = REFERENCE_PREDICTORS["stay still"]

    def thrown_away(x, q, ids, steps):
        px, pq = still(x, q, ids, 2)
        px = px.clone()
        px[1] += 1e3
        raise RolloutDiverged(1, steps, float(px[1].abs().max()), px, pq)

    ds = SceneDataset(FIXTURE_ROOT, "bowling", "test", future=1)
    out = evaluate_predictor(thrown_away, ds, images=False)
    assert out["diverged"] == {"scene_00000": {"step": 2, "extent_m": pytest.approx(1e3, rel=0.01)}}
    assert out["CD"] > 1e4 and out["delta_avg"] == 0.0  # scored where the model left the scene, 1 km away
    assert evaluate_predictor(still, ds, images=False)["diverged"] == {}

    def nan_step(x, q, ids, offsets):  # a model whose first prediction is NaN
        return torch.full_like(x[2], float("nan")), q

    out = evaluate_predictor(lambda x, q, ids, steps: wg.rollout(nan_step, x, q, ids, steps), ds, images=False)
    assert out["diverged"] == {"scene_00000": {"step": 1, "extent_m": None}}
    assert out["CD"] == pytest.approx(evaluate_predictor(still, ds, images=False)["CD"])  # held at the input
    json.dumps(out, allow_nan=False)  # eval.json stays valid JSON

    # Validation names the diverged scenes beside its means, and so does a study's report over seeds.
    from warpgs.study import study_report
    from warpgs.train import TrainConfig
    from warpgs.train.loop import _validation_scores

    scores = _validation_scores(thrown_away, [ds], TrainConfig(scenarios=("bowling",)), "cpu")
    assert scores["bowling"]["diverged"] == ["scene_00000"] and scores["bowling"]["CD"] > 1e4
    assert _validation_scores(still, [ds], TrainConfig(scenarios=("bowling",)), "cpu")["bowling"]["diverged"] == []
    fine = evaluate_predictor(still, ds, images=False)
    evals = [{"warpgs (trained)": fine, "stay still": fine}, {"warpgs (trained)": out, "stay still": fine}]
    report = study_report({"bowling": {"warpgs": evals}}, tmp_path / "diverging", "diverging")
    assert "warpgs: 1 of 2 seeds diverged on some test scenes (0, 1 scenes a seed)" in report
    assert "diverged" not in study_report({"bowling": {"warpgs": evals[:1]}}, tmp_path / "fine", "fine")
