import json

import numpy as np
import pytest
import torch

import warpgs as wg


def test_look_at_puts_the_target_at_the_principal_point():
    cams = wg.Cameras.look_at([[1.0, 0.5, 0.8], [-0.3, -1.0, 0.4]], [0.0, 0.0, 0.1], width=320, height=240,
                              fov_x_deg=90)
    uv, z = cams.project(torch.tensor([[0.0, 0.0, 0.1]]))
    assert torch.allclose(uv[:, 0], torch.tensor([[160.0, 120.0]] * 2), atol=1e-4)
    assert bool((z > 0).all())
    assert torch.allclose(cams.K[:, 0, 0], torch.tensor([160.0, 160.0]))  # 90 degrees: f = W / 2
    # World up (+Z) appears upwards in the image (OpenCV +Y down): a point above the target has smaller v.
    uv_up, _ = cams.project(torch.tensor([[0.0, 0.0, 0.2]]))
    assert bool((uv_up[:, 0, 1] < 120).all())
    assert torch.allclose(cams.centers, torch.tensor([[1.0, 0.5, 0.8], [-0.3, -1.0, 0.4]]), atol=1e-5)


def test_unproject_inverts_project():
    cams = wg.Cameras.from_rig("table4", width=160, height=120)
    points = torch.rand(50, 3, dtype=torch.float64) * 0.3
    uv, z = cams.to(dtype=torch.float64).project(points)
    assert torch.allclose(cams.unproject(uv, z), points.expand(len(cams), -1, -1), atol=1e-6)
    with pytest.raises(ValueError, match="uv: expected shape"):
        cams.unproject(uv[0], z[0])
    with pytest.raises(ValueError, match="z: expected shape"):
        cams.unproject(uv, z[:, :3])


def test_projection_matches_the_pinhole_formula():
    K = torch.tensor([[[200.0, 0, 50], [0, 180, 40], [0, 0, 1]]])
    w2c = torch.eye(4)[None].clone()
    w2c[0, :3, 3] = torch.tensor([0.1, -0.2, 2.0])
    cams = wg.Cameras(K, w2c, 100, 80)
    p = torch.tensor([[0.3, 0.4, 0.5], [0.0, 0.0, -3.0]])
    uv, z = cams.project(p)
    x, y, zz = 0.4, 0.2, 2.5
    assert torch.allclose(uv[0, 0], torch.tensor([200 * x / zz + 50, 180 * y / zz + 40]))
    assert torch.allclose(z[0], torch.tensor([2.5, -1.0]))
    assert bool(torch.isnan(uv[0, 1]).all())  # behind the camera


def test_ring_rig_and_shipped_rig():
    cams = wg.Cameras.from_rig("table4")
    assert len(cams) == 4 and (cams.width, cams.height) == (640, 480)
    c = cams.centers
    assert torch.allclose(c[:, 2], torch.full((4,), 0.55))
    assert torch.allclose(torch.linalg.norm(c[:, :2], dim=1), torch.full((4,), 0.9), atol=1e-5)
    assert len(wg.Cameras.from_rig("table4", num_cameras=6)) == 6
    with pytest.raises(ValueError, match="unknown camera rig 'nope'.*table4"):
        wg.Cameras.from_rig("nope")
    with pytest.raises(ValueError, match="num_cameras"):
        wg.Cameras.ring(num_cameras=0)


def test_json_round_trip_and_fixture(tmp_path, fixture_scene):
    cams = wg.Cameras.from_json(fixture_scene / "camera_meta.json")
    meta = json.loads((fixture_scene / "camera_meta.json").read_text())
    assert cams.names == meta["cam_id"] and (cams.width, cams.height) == (meta["w"], meta["h"])
    assert np.allclose(cams.w2c.numpy(), np.asarray(meta["w2c"]), atol=1e-6)
    cams.to_json(tmp_path / "camera_meta.json")
    again = wg.Cameras.from_json(tmp_path / "camera_meta.json")
    assert torch.equal(again.K, cams.K) and torch.equal(again.w2c, cams.w2c) and again.names == cams.names
    assert set(json.loads((tmp_path / "camera_meta.json").read_text())) == {"h", "w", "cam_id", "k", "w2c"}


def test_subsets_cat_and_transformed():
    cams = wg.Cameras.ring(num_cameras=4, width=64, height=48)
    sub = cams[1:3]
    assert sub.names == ["cam1", "cam2"] and torch.equal(sub.w2c, cams.w2c[1:3])
    assert len(wg.Cameras.cat([cams, sub])) == 6
    with pytest.raises(ValueError, match="image size"):
        wg.Cameras.cat([cams, wg.Cameras.ring(width=32, height=24)])
    # Rotating the world and the cameras together leaves every projection unchanged.
    a = 0.7
    T = torch.eye(4)
    T[:2, :2] = torch.tensor([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    T[:3, 3] = torch.tensor([0.1, 0.2, 0.0])
    p = torch.rand(10, 3) * 0.2
    uv, _ = cams.project(p)
    uv2, _ = cams.transformed(T).project(p @ T[:3, :3].T + T[:3, 3])
    assert torch.allclose(uv, uv2, atol=1e-3)


@pytest.mark.parametrize("kwargs,err,match", [
    (dict(K=torch.eye(3)[None], w2c=torch.eye(4)[None], width=0, height=4), ValueError, "width"),
    (dict(K=torch.eye(3)[None], w2c=torch.eye(4)[None], width=4, height=2.5), TypeError, "height: expected an int"),
    (dict(K=torch.eye(3), w2c=torch.eye(4)[None], width=4, height=4), ValueError, "K: expected shape"),
    (dict(K=torch.eye(3)[None], w2c=torch.eye(4).expand(2, 4, 4), width=4, height=4),
     ValueError, "w2c: expected shape"),
    (dict(K=torch.eye(3, dtype=torch.float64)[None], w2c=torch.eye(4)[None], width=4, height=4),
     TypeError, "w2c: expected dtype"),
    (dict(K=torch.eye(3, dtype=torch.int64)[None], w2c=torch.eye(4)[None], width=4, height=4),
     TypeError, "K: expected float32"),
    (dict(K=-torch.eye(3)[None], w2c=torch.eye(4)[None], width=4, height=4), ValueError, "focal lengths"),
    (dict(K=torch.tensor([[[1.0, 0.1, 0], [0, 1, 0], [0, 0, 1]]]), w2c=torch.eye(4)[None], width=4, height=4),
     ValueError, "skew"),
    (dict(K=torch.eye(3)[None], w2c=2 * torch.eye(4)[None], width=4, height=4), ValueError, "last row"),
    (dict(K=torch.eye(3)[None], w2c=torch.diag(torch.tensor([1.0, 1, -1, 1]))[None], width=4, height=4),
     ValueError, "rotation"),
    (dict(K=torch.full((1, 3, 3), float("nan")), w2c=torch.eye(4)[None], width=4, height=4), ValueError, "NaN"),
    (dict(K=torch.eye(3)[None], w2c=torch.eye(4)[None], width=4, height=4, names=["a", "b"]), ValueError, "names"),
    (dict(K=[[1, 0, 0]], w2c=torch.eye(4)[None], width=4, height=4), TypeError, "K: expected a torch.Tensor"),
])
def test_bad_cameras(kwargs, err, match):
    with pytest.raises(err, match=match):
        wg.Cameras(**kwargs)


def test_bad_points_and_json(tmp_path):
    cams = wg.Cameras.ring(width=8, height=6)
    with pytest.raises(ValueError, match="points: expected shape"):
        cams.project(torch.zeros(3, 2))
    (tmp_path / "c.json").write_text("{not json")
    with pytest.raises(ValueError, match="c.json: not a readable JSON"):
        wg.Cameras.from_json(tmp_path / "c.json")
    (tmp_path / "c.json").write_text(json.dumps({"h": 4, "w": 4, "k": [[1, 0, 0]], "w2c": "x"}))
    with pytest.raises(ValueError, match="c.json"):
        wg.Cameras.from_json(tmp_path / "c.json")
    (tmp_path / "c.json").write_text(json.dumps({"h": 4, "k": []}))
    with pytest.raises(ValueError, match=r"missing keys \['w', 'w2c'\]"):
        wg.Cameras.from_json(tmp_path / "c.json")
    with pytest.raises(ValueError, match="coincides"):
        wg.Cameras.look_at([[0, 0, 1]], [0, 0, 1], 8, 6)
    with pytest.raises(ValueError, match="up"):
        wg.Cameras.look_at([[0, 0, 1]], [0, 0, 0], 8, 6)
