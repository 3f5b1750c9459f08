"""The scene-layout reader on the independent fixture, and the restricted unpickler."""

import pickle
import shutil

import numpy as np
import pytest
import torch

import warpgs as wg
from warpgs.data import SceneDataset, colour_key, load_npz
from warpgs.npzfile import safe_loads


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
    assert scene.num_frames == 23 and len(scene.gs_frames) == 20 and scene.num_objects == 5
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


def test_pose_of_lowest_error_camera_is_used(fixture_scene, tmp_path):
    scene_dir = tmp_path / "bowling" / "test" / "scene_00000"
    shutil.copytree(fixture_scene, scene_dir)
    path = scene_dir / "obj_poses" / "cam1" / "obj_poses.npz"
    data = load_npz(path)
    key = colour_key((255, 0, 255))
    data["obj_poses"][key][3] = np.diag([1.0, 1.0, 1.0, 1.0])
    data["obj_poses"][key][3][:3, 3] = [9.0, 9.0, 9.0]
    data["obj_poses_error"][key][3] = -1.0  # better than every other camera
    np.savez(path, obj_poses=np.array(data["obj_poses"], dtype=object),
             obj_poses_error=np.array(data["obj_poses_error"], dtype=object))
    scene = SceneDataset(tmp_path, "bowling", "test").scenes[0]
    assert np.allclose(scene.poses[3, 0, :3, 3], 9.0)


def test_bad_layouts(fixture_scene, tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        SceneDataset(tmp_path, "bowling", "test")
    scene_dir = tmp_path / "bowling" / "test" / "scene_00000"
    shutil.copytree(fixture_scene, scene_dir)
    (scene_dir / "rgb" / "cam2" / "00022.png").unlink()
    with pytest.raises(ValueError, match="disagree on the number of frames"):
        SceneDataset(tmp_path, "bowling", "test")
    with pytest.raises(ValueError, match="id_mode"):
        SceneDataset(fixture_scene.parents[2], "bowling", "test", id_mode="max")
