"""python -m warpgs.prepare on simulated raw scenes: association, splats, object ids, poses, faults."""

import shutil
import warnings

import numpy as np
import pytest
import torch
import trimesh
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

import warpgs as wg
from warpgs.data.generate import generate_scene
from warpgs.data.raw import RawScene, simulate_raw_scene
from warpgs.data.scene import Scene, SceneDataset
from warpgs.prepare import PrepareConfig, prepare_scene

FAST = PrepareConfig(iterations=40, max_gaussians=2500, device="cpu")


def _id_accuracy(sim: Scene, out: Scene, match: dict, frame: int) -> float:
    """Fraction of frame ``frame``'s Gaussians whose id is the nearest simulated surface's object."""
    gt = sim.ground_truth()["poses"]
    g = out.gaussians(frame)
    distances = []
    for i, path in enumerate(sorted((sim.path / "gt" / "meshes").glob("*.obj"))):
        surface = trimesh.load(path).sample(4000, seed=i)
        distances.append(cKDTree(surface @ gt[frame, i, :3, :3].T + gt[frame, i, :3, 3]).query(g.means.numpy())[0])
    truth = np.stack(distances, 1).argmin(1)
    ours = np.array([match[int(o)] for o in g.object_ids])
    return float((ours == truth).mean())


def _pose_errors(sim: Scene, out: Scene, match: dict) -> dict:
    """Per our object: worst (translation [m] of its frame-0 centre, rotation [deg]) over the frames."""
    gt = sim.ground_truth()["poses"]
    P = out.poses
    worst = {}
    for o, i in match.items():
        centre = np.append(P[0, o, :3, 3], 1.0)
        t_max, r_max = 0.0, 0.0
        for f in range(out.num_frames):
            ours, true = P[f, o] @ np.linalg.inv(P[0, o]), gt[f, i] @ np.linalg.inv(gt[0, i])
            t_max = max(t_max, float(np.linalg.norm((ours @ centre - true @ centre)[:3])))
            R = ours[:3, :3] @ true[:3, :3].T
            r_max = max(r_max, float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))))
        worst[o] = (t_max, r_max)
    return worst


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    root = tmp_path_factory.mktemp("prepare")
    sim = root / "cube_stacks" / "train" / "scene_00000"
    generate_scene(sim, "cube_stacks", 3, wg.Cameras.from_rig("table4", width=128, height=96), num_frames=4)
    raw = simulate_raw_scene(sim, root / "raw", seed=1)
    assert sorted(p.name for p in raw.iterdir()) == ["camera_meta.json", "depth", "masks", "rgb", "tracks"]  # no gt/
    return sim, raw


@pytest.fixture(scope="module")
def prepared(simulated, tmp_path_factory):
    sim, raw = simulated
    out = tmp_path_factory.mktemp("prepared") / "cube_stacks" / "train" / "scene_00000"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a clean raw scene prepares without warnings
        report = prepare_scene(raw, out, FAST, progress=False)
    return sim, out, report


def _match_objects(sim: Scene, out: Scene) -> dict:
    """Our object index -> the simulated object index, by frame-0 position."""
    gt = sim.ground_truth()["poses"]
    cost = np.linalg.norm(out.poses[0, :, None, :3, 3] - gt[0, None, :, :3, 3], axis=2)
    rows, cols = linear_sum_assignment(cost)
    assert cost[rows, cols].max() < 0.04  # frame-0 object centres are the centroids of what the cameras see
    return dict(zip(rows.tolist(), cols.tolist()))


def test_masks_get_one_id_per_object_in_every_camera(prepared):
    sim, out, report = prepared
    sim, out = Scene(sim), Scene(out)
    match = _match_objects(sim, out)
    # Every camera's shuffled mask ids (and the colour masks of cam0) land on the same object.
    for frame in range(out.num_frames):
        ours, truth = out.labels(frame), sim.labels(frame)
        both = (ours > 0) & (truth > 0)
        mapped = torch.tensor([match.get(int(o) - 1, -1) + 1 for o in range(out.num_objects + 1)])[ours]
        assert bool((mapped[both] == truth[both]).all())
        assert bool(((ours > 0) == (truth > 0)).all())
    assert report["objects"] == out.num_objects == len(match)
    assert len(set(report["mask_ids"]["cam1"].values())) == len(report["mask_ids"]["cam1"])


def test_splats_reach_30_db_on_the_input_views(prepared):
    _, out, report = prepared
    psnr = [p for per_view in report["psnr"].values() for p in per_view.values()]
    assert len(report["psnr"]) == Scene(out).num_frames - 3 and len(psnr) == 4 * len(report["psnr"])
    assert min(psnr) >= 30.0
    # Re-rendering the written Gaussians reproduces what the report measured.
    scene = Scene(out)
    g = scene.gaussians(0)
    rgb = wg.render(g, scene.cameras).rgb
    mse = float(((rgb - scene.images(0)) ** 2).mean())
    assert 10 * np.log10(1 / mse) >= 30.0


def test_object_ids_of_gaussians(prepared):
    sim, out, _ = prepared
    sim, out = Scene(sim), Scene(out)
    match = _match_objects(sim, out)
    for frame in range(out.num_gs_frames):
        # Measured 95-96% at 128x96 (the misses lie within ~5 mm of two touching cubes); 98% at 640x480.
        assert _id_accuracy(sim, out, match, frame) >= 0.93


def test_object_poses_follow_the_simulation(prepared):
    """Within 1 cm everywhere; within 3 degrees for objects the cameras see with >= 250 pixels.

    Measured at 128x96: 0.32 cm worst; rotations <= 2.9 degrees where >= 250 pixels see the
    object, 9.5 for a cube seen by 68 pixels. (640x480, 20 frames: 0.06 cm, 1.0 degrees.)
    """
    sim, out, _ = prepared
    sim, out = Scene(sim), Scene(out)
    assert out.pose_found.all()
    pixels = np.stack([(out.labels(f)[:, None] == torch.arange(1, out.num_objects + 1)[None, :, None, None])
                       .sum((0, 2, 3)).numpy() for f in range(out.num_frames)]).min(0)
    for o, (t_max, r_max) in _pose_errors(sim, out, _match_objects(sim, out)).items():
        assert t_max <= 0.01, o
        assert r_max <= (3.0 if pixels[o] >= 250 else 12.0), (o, pixels[o], r_max)


@pytest.mark.slow
def test_paper_resolution_meets_the_targets(tmp_path):
    """640x480, 4 cameras, a collapsing tower of cubes: splats >= 30 dB, ids >= 97%, poses within
    1 cm and 3 degrees (measured 32.5 dB, 97.7-98.2%, 0.03 cm, 0.7 degrees; ~4 minutes on 2 cores)."""
    sim = tmp_path / "sim"
    generate_scene(sim, "cube_stacks", 3, wg.Cameras.from_rig("table4", width=640, height=480), num_frames=4)
    raw = simulate_raw_scene(sim, tmp_path / "raw", seed=1)
    report = prepare_scene(raw, tmp_path / "out", PrepareConfig(device="cpu"), progress=False)
    assert min(p for per_view in report["psnr"].values() for p in per_view.values()) >= 30.0
    sim, out = Scene(sim), Scene(tmp_path / "out")
    match = _match_objects(sim, out)
    assert min(_id_accuracy(sim, out, match, f) for f in range(out.num_gs_frames)) >= 0.97
    for o, (t_max, r_max) in _pose_errors(sim, out, match).items():
        assert t_max <= 0.01 and r_max <= 3.0, (o, t_max, r_max)


def test_prepared_scene_trains(prepared):
    _, out, _ = prepared
    dataset = SceneDataset(out.parents[2], "cube_stacks", "train", future=1)
    sample = dataset[0]
    assert sample.positions.shape[0] == 4 and torch.isfinite(sample.positions).all()


def test_missing_frames_and_empty_masks_warn_and_still_prepare(simulated, tmp_path):
    _, raw = simulated
    broken = tmp_path / "raw"
    shutil.copytree(raw, broken)
    (broken / "rgb" / "cam2" / f"{RawScene(raw).first_frame + 2:05d}.png").unlink()  # one camera misses frame 2
    masks = sorted((broken / "masks" / "cam3").glob("*.png"))
    import cv2
    for path in masks[3:]:  # every object leaves camera 3's view
        cv2.imwrite(str(path), np.zeros((96, 128), np.uint8))
    (broken / "tracks" / "cam1.npz").unlink()
    with pytest.warns(UserWarning) as caught:
        report = prepare_scene(broken, tmp_path / "out", PrepareConfig(iterations=10, max_gaussians=1500, device="cpu"),
                               progress=False)
    text = " ".join(str(w.message) for w in caught)
    assert "cam2" in text and "cam1.npz" in text
    scene = Scene(tmp_path / "out")
    assert scene.num_frames == RawScene(raw).num_frames and scene.num_objects == report["objects"]
    assert scene.labels(2)[2].sum() == 0  # the missing frame is written empty
    assert np.isfinite(scene.poses).all()


def test_stereo_depth_files_and_a_frame_no_camera_has(simulated, tmp_path):
    """depth/<cam>/<frame>.npy (float metres) reads like the PNGs; a frame missing everywhere
    repeats the previous frame's Gaussians, with a warning."""
    import cv2

    _, raw = simulated
    alt = tmp_path / "raw"
    shutil.copytree(raw, alt)
    for png in sorted((alt / "depth").rglob("*.png")):
        np.save(png.with_suffix(".npy"), cv2.imread(str(png), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0)
        png.unlink()
    first = RawScene(raw).first_frame  # files are numbered by video frame
    for cam in RawScene(raw).cameras.names:
        (alt / "rgb" / cam / f"{first + 1:05d}.png").unlink()
    with pytest.warns(UserWarning, match="frame 1: no camera sees an object"):
        prepare_scene(alt, tmp_path / "out", PrepareConfig(iterations=10, max_gaussians=1500, device="cpu"),
                      progress=False)
    out = tmp_path / "out" / "gs"
    assert (out / str(first + 1) / "params_coarse.npz").read_bytes() == \
        (out / str(first) / "params_coarse.npz").read_bytes()
    assert np.isfinite(Scene(tmp_path / "out").poses).all()


def _first(raw) -> int:
    """The video frame a raw scene starts at (its smallest rgb file name)."""
    return min(int(f.stem) for f in (raw / "rgb").rglob("*.png"))


@pytest.mark.parametrize("damage, message", [
    (lambda p: (p / "camera_meta.json").unlink(), "camera_meta.json"),
    (lambda p: np.savez(p / "tracks" / "cam0.npz", xy=np.zeros((3, 2))), "xy must be"),
    (lambda p: [f.unlink() for f in (p / "rgb").rglob("*.png")], "no frames"),
    (lambda p: [f.unlink() for f in sorted((p / "rgb").rglob("*.png")) if int(f.stem) > _first(p) + 2], "at least 4"),
    (lambda p: [f.unlink() for f in sorted((p / "masks").rglob("*.png")) if int(f.stem) == _first(p)],
     "frame 0 has no camera"),
])
def test_bad_raw_scenes_get_clear_errors(simulated, tmp_path, damage, message):
    _, raw = simulated
    broken = tmp_path / "raw"
    shutil.copytree(raw, broken)
    damage(broken)
    with pytest.raises(ValueError, match=message):
        prepare_scene(broken, tmp_path / "out", FAST, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["raw"]  # no output, no temporary folder


@pytest.mark.parametrize("field, value, err", [("iterations", -1, ValueError), ("max_gaussians", 0, ValueError),
                                               ("min_track_points", 2.5, TypeError), ("icp_distance", 0.0, ValueError),
                                               ("association_radius", float("nan"), ValueError),
                                               ("device", "tpu", ValueError)])
def test_bad_settings_get_clear_errors(field, value, err):
    with pytest.raises(err, match=field):
        PrepareConfig(**{field: value})


def test_cli_prints_the_timings(simulated, tmp_path, capsys):
    from warpgs.prepare.__main__ import main

    _, raw = simulated
    main([str(raw), "--out", str(tmp_path / "out"), "--iterations", "5", "--max-gaussians", "800", "--device", "cpu"])
    text = capsys.readouterr().out
    assert "| gaussian splatting + object ids |" in text and "PSNR" in text
    assert Scene(tmp_path / "out").num_objects >= 1
