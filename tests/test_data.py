"""The scene-layout reader on the independent fixture, and the restricted unpickler."""

import pickle
import shutil

import numpy as np
import pytest
import torch

import warpgs as wg
from warpgs.data import Scene, SceneDataset, colour_key, load_npz
from warpgs.data.scene import RELEASE_EXCLUDED_SCENES
from warpgs.formats.npzfile import safe_loads


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("echo pwned > /tmp/warpgs_pwned",))


def test_restricted_unpickler_refuses_code(tmp_path):
    payload = pickle.dumps({"a": _Evil()})
    with pytest.raises(pickle.UnpicklingError, match="refusing to load posix.system|refusing to load os.system"):
        safe_loads(payload)
    np.savez(tmp_path / "evil.npz", obj_poses=np.array(_Evil(), dtype=object))
    with pytest.raises(ValueError, match="evil.npz: key 'obj_poses': refusing to load"):
        load_npz(tmp_path / "evil.npz")
    ok = {"k": [1, 2.5, ("x", np.arange(3))], "d": {0: np.eye(4)}}
    np.savez(tmp_path / "ok.npz", v=np.array(ok, dtype=object), plain=np.ones(3))
    back = load_npz(tmp_path / "ok.npz")
    assert back["v"]["k"][:2] == [1, 2.5] and np.array_equal(back["v"]["d"][0], np.eye(4))
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="junk.npz: not a readable .npz"):
        load_npz(tmp_path / "junk.npz")


def test_fixture_loads_unchanged(fixture_scene):
    ds = SceneDataset(fixture_scene.parents[2], "bowling", "test", future=3)
    scene = ds.scenes[0]
    assert scene.first_frame == 35 and scene.video_frame(0) == 35  # numbered by video frame, as released
    assert scene.num_frames == 23 and scene.num_gs_frames == 20 and scene.num_objects == 5
    assert scene.rgb_files[0][0].name == "00035.png" and scene.gs_folder(19).name == "54"
    assert len(ds) == 18  # windows start at 0..17: frames s..s+5 all have rgb
    assert colour_key((255, 0, 128)) == "1.0_0.0_0.5019607843137255"
    s = ds[4]
    n = len(s.gaussians)
    assert s.positions.shape == (6, n, 3) and s.quats.shape == (6, n, 4)
    assert s.images.shape == (3, 4, 120, 160, 3) and s.labels.shape == (3, 4, 120, 160)
    assert s.gaussians.object_ids.dtype == torch.int64 and int(s.gaussians.object_ids.max()) == 4
    # The first input frame is the reference frame itself.
    assert torch.allclose(s.positions[0], s.gaussians.means, atol=1e-5)
    # Pseudo-label poses are the per-frame best of the noisy per-camera estimates: close to the truth.
    gt = scene.ground_truth()
    err = np.linalg.norm(scene.poses[:, :, :3, 3] - gt["poses"][:, :, :3, 3], axis=-1)
    assert err.max() < 0.02 and err.mean() < 0.005
    # Gaussians moved to a target frame overlay that frame's masks.
    g = s.gaussians.replace(means=s.positions[3], quats=s.quats[3])
    out = wg.render(g, s.cameras)
    inside = s.labels[0] > 0
    assert out.alpha[inside].mean() > 0.9 and out.alpha[~inside].mean() < 0.05
    assert scene.depth(0).shape == (4, 120, 160)
    soft = SceneDataset(fixture_scene.parents[2], "bowling", "test", id_mode="soft")[4].gaussians
    assert soft.object_ids.shape == (n, 5) and torch.allclose(soft.object_ids.sum(1), torch.ones(n))
    agree = (soft.object_ids.argmax(1) == s.gaussians.object_ids).float().mean()
    assert 0.5 < agree < 1.0  # noisy scores from occluded views: voting and summing disagree near ambiguity


def test_a_scenes_frames_share_one_denoising_plan_and_keep_their_ids(fixture_scene):
    """The id denoising's knn stages are planned on the first frame read and reused: the ids are those
    of a search planned for each frame (knn is exact at any stage count)."""
    scene = Scene(fixture_scene)
    for t in (5, 0, scene.num_gs_frames - 1):
        shared = scene.gaussians(t).object_ids  # planned on frame 5
        alone = Scene(fixture_scene).gaussians(t).object_ids  # planned on frame t
        assert torch.equal(shared, alone), t


def test_pose_of_lowest_error_camera_is_used(fixture_scene, tmp_path):
    scene_dir = tmp_path / "bowling" / "test" / "scene_00000"
    shutil.copytree(fixture_scene, scene_dir)
    path = scene_dir / "obj_poses" / "cam1" / "obj_poses.npz"
    data = load_npz(path)
    key = colour_key((255, 0, 255))
    data["obj_poses"][key][38] = np.diag([1.0, 1.0, 1.0, 1.0])  # video frame 38 = offset 3
    data["obj_poses"][key][38][:3, 3] = [9.0, 9.0, 9.0]
    data["obj_poses_error"][key][38] = -1.0  # better than every other camera
    np.savez(path, obj_poses=np.array(data["obj_poses"], dtype=object),
             obj_poses_error=np.array(data["obj_poses_error"], dtype=object))
    scene = SceneDataset(tmp_path, "bowling", "test").scenes[0]
    assert np.allclose(scene.poses[3, 0, :3, 3], 9.0)


def _copy_fixture(fixture_scene, root, name="scene_00000"):
    scene_dir = root / "bowling" / "test" / name
    shutil.copytree(fixture_scene, scene_dir)
    return scene_dir


def _rewrite_npz(path, **changed):
    data = load_npz(path)
    data.update(changed)
    np.savez(path, **{k: np.array(v, dtype=object) if isinstance(v, dict) else v for k, v in data.items()})


def test_bad_layouts(fixture_scene, tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        SceneDataset(tmp_path, "bowling", "test")
    scene_dir = _copy_fixture(fixture_scene, tmp_path)
    (scene_dir / "rgb" / "cam2" / "00057.png").unlink()
    with pytest.raises(ValueError, match="rgb/cam2 misses video frame 57"):
        SceneDataset(tmp_path, "bowling", "test")
    with pytest.raises(ValueError, match="id_mode"):
        SceneDataset(fixture_scene.parents[2], "bowling", "test", id_mode="max")


def test_gap_in_gs_frames_is_named(fixture_scene, tmp_path):
    scene_dir = _copy_fixture(fixture_scene, tmp_path)
    shutil.rmtree(scene_dir / "gs" / "40")
    with pytest.raises(ValueError, match="scene_00000: gs/ frames 35..54 miss frame 40"):
        SceneDataset(tmp_path, "bowling", "test")


def test_rgb_beyond_the_range_is_refused(fixture_scene, tmp_path):
    scene_dir = _copy_fixture(fixture_scene, tmp_path)
    shutil.rmtree(scene_dir / "gs" / "54")  # the last gs/ frame: rgb/ now holds four frames more
    with pytest.raises(ValueError, match="holds video frame 57"):
        SceneDataset(tmp_path, "bowling", "test")


def test_start_frame_is_the_smallest_gs_folder(fixture_scene, tmp_path):
    scene_dir = _copy_fixture(fixture_scene, tmp_path)
    shutil.rmtree(scene_dir / "gs" / "35")
    for kind in ("rgb", "seg", "depth"):
        for cam in ("cam0", "cam1", "cam2", "cam3"):
            (scene_dir / kind / cam / "00035.png").unlink()
    scene = Scene(scene_dir)
    original = Scene(fixture_scene)
    assert scene.first_frame == 36 and scene.num_gs_frames == 19
    assert np.allclose(scene.poses, original.poses[1:])  # poses keyed by video frame line up
    assert torch.equal(scene.images(0), original.images(1))
    assert torch.equal(scene.gaussians(0).means, original.gaussians(1).means)


def test_colour_map_is_the_union_over_cameras(fixture_scene, tmp_path):
    scene_dir = _copy_fixture(fixture_scene, tmp_path)
    for frame in (scene_dir / "gs").iterdir():
        path = frame / "gs_soft_ids_coarse.npz"
        table = load_npz(path)["obj_id_to_color"]
        table["cam0"] = table["cam0"][:2]  # objects 3..5 only in other cameras' lists
        table["cam1"] = table["cam1"][2:4]
        table["cam2"], table["cam3"] = [], [table["cam3"][4]]
        _rewrite_npz(path, obj_id_to_color=table)
    scene = Scene(scene_dir)
    assert np.array_equal(scene.object_colours, Scene(fixture_scene).object_colours)
    path = scene_dir / "gs" / "35" / "gs_soft_ids_coarse.npz"
    table = load_npz(path)["obj_id_to_color"]
    table["cam2"] = [(2, [255, 0, 255])]  # object 1's colour given to object 2 as well
    _rewrite_npz(path, obj_id_to_color=table)
    with pytest.raises(ValueError, match=r"colour \[255, 0, 255\] two ids, 1 and 2"):
        Scene(scene_dir)


def test_unmatched_pose_key_is_an_error(fixture_scene, tmp_path):
    scene_dir = _copy_fixture(fixture_scene, tmp_path)
    path = scene_dir / "obj_poses" / "cam2" / "obj_poses.npz"
    data = load_npz(path)
    key = colour_key((255, 0, 255))
    data["obj_poses"]["0.2_0.2_0.2"] = data["obj_poses"].pop(key)
    data["obj_poses_error"]["0.2_0.2_0.2"] = data["obj_poses_error"].pop(key)
    _rewrite_npz(path, **data)
    with pytest.raises(ValueError, match="cam2/obj_poses.npz: obj_poses key '0.2_0.2_0.2' matches no object colour"):
        Scene(scene_dir)


def test_non_rigid_pose_is_an_error(fixture_scene, tmp_path):
    scene_dir = _copy_fixture(fixture_scene, tmp_path)
    path = scene_dir / "obj_poses" / "cam1" / "obj_poses.npz"
    data = load_npz(path)
    key = colour_key((0, 255, 255))
    data["obj_poses"][key][40] = np.diag([2.0, 2.0, 2.0, 1.0])
    _rewrite_npz(path, **data)
    with pytest.raises(ValueError, match=r"obj_poses\['0.0_1.0_1.0'\]\[40\] is not a finite rigid 4x4 pose"):
        Scene(scene_dir)


def test_excluded_scene_numbers_are_skipped(fixture_scene, tmp_path, capsys):
    _copy_fixture(fixture_scene, tmp_path, "scene_00013")  # bowling 13: excluded by the paper
    _copy_fixture(fixture_scene, tmp_path, "scene_00014")
    ds = SceneDataset(tmp_path, "bowling", "test")
    assert [s.name for s in ds.scenes] == ["scene_00014"] and ds.skipped == {"scene_00013": "excluded by the paper"}
    assert "skipped 1 scene(s) the paper excluded" in capsys.readouterr().out
    assert len(SceneDataset(tmp_path, "bowling", "test", include_excluded=True).scenes) == 2
    assert 13 in RELEASE_EXCLUDED_SCENES["bowling"] and len(RELEASE_EXCLUDED_SCENES["cube_stacks"]) == 22


def test_scene_too_short_for_the_rollout_is_skipped(fixture_scene, tmp_path, capsys):
    _copy_fixture(fixture_scene, tmp_path, "scene_00001")
    short = _copy_fixture(fixture_scene, tmp_path, "scene_00002")
    for v in range(39, 55):  # keep gs/ 35..38: four gs/ frames, rgb/ seg/ 35..41
        shutil.rmtree(short / "gs" / str(v))
    for kind in ("rgb", "seg", "depth"):
        for cam in ("cam0", "cam1", "cam2", "cam3"):
            for v in range(42, 58):
                (short / kind / cam / f"{v:05d}.png").unlink()
    ds = SceneDataset(tmp_path, "bowling", "test", future=5)
    assert [s.name for s in ds.scenes] == ["scene_00001"] and len(ds) == 20 - 5 + 1
    assert "skipping scene_00002: 4 gs/ frames, fewer than the 5 needed" in capsys.readouterr().out
    assert len(SceneDataset(tmp_path, "bowling", "test", future=4).scenes) == 2
    shutil.rmtree(tmp_path / "bowling" / "test" / "scene_00001")
    with pytest.raises(ValueError, match="no usable scene"):
        SceneDataset(tmp_path, "bowling", "test", future=5)


def test_inconsistent_scenes_are_refused_or_warned(fixture_scene, tmp_path):
    scene_dir = _copy_fixture(fixture_scene, tmp_path)
    path = scene_dir / "gs" / "36" / "gs_soft_ids_coarse.npz"
    data = load_npz(path)
    gamma = data["gaussian_ids_to_object_ids"]
    _rewrite_npz(path, gaussian_ids_to_object_ids=gamma[:, :, :3])  # 3 object columns, 5 colours
    with pytest.raises(ValueError, match="has 3 object columns, obj_id_to_color has 5 objects"):
        Scene(scene_dir).gaussians(1)
    _rewrite_npz(path, gaussian_ids_to_object_ids=np.zeros_like(gamma))  # every Gaussian background
    with pytest.raises(ValueError, match="every Gaussian has zero scores"):
        Scene(scene_dir).gaussians(1)
    padded = np.concatenate([gamma, np.zeros((*gamma.shape[:2], 6), gamma.dtype)], 2)  # padded as released
    _rewrite_npz(path, gaussian_ids_to_object_ids=padded)
    assert torch.equal(Scene(scene_dir).gaussians(1).object_ids, Scene(fixture_scene).gaussians(1).object_ids)
    # float64 Gaussians (what Gaussians.save writes for a float64 scene) are read as float32.
    params = scene_dir / "gs" / "37" / "params_coarse.npz"
    p = dict(np.load(params))
    np.savez(params, **{k: v.astype(np.float64) if v.dtype.kind == "f" else v for k, v in p.items()})
    assert Scene(scene_dir).gaussians(2).dtype == torch.float32
    # No obj_poses at all: every object stays put, and the reader says so.
    shutil.rmtree(scene_dir / "obj_poses")
    with pytest.warns(UserWarning, match="no camera has a pose of object 1"):
        Scene(scene_dir)
