"""USD and .ply export of rollouts: every time code read back with pxr, the CLI, bad input."""

import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import DEVICES, make_fixture_run, random_gaussians

import warpgs as wg
from warpgs.model.rotations import quat_multiply

pytest.importorskip("pxr")  # usd-core (a dependency; absent on bare GPU test machines)
from pxr import Usd, UsdGeom, UsdVol  # noqa: E402


def spinning_rollout(frames=5, n=60, object_ids="hard", name="spin", cameras=True):
    """Three rigid objects turning about z at different rates and rising."""
    g = random_gaussians(n, object_ids=object_ids)
    ids = g.object_ids if g.object_ids.ndim == 1 else g.object_ids.argmax(1)
    angle = torch.arange(frames, dtype=torch.float32)[:, None] * 0.3 * (1 + ids)[None]
    c, s = torch.cos(angle), torch.sin(angle)
    x0 = g.means
    x = torch.stack([c * x0[:, 0] - s * x0[:, 1], s * x0[:, 0] + c * x0[:, 1], x0[:, 2] + 0.01 * angle], -1)
    half = angle / 2
    spin = torch.stack([torch.cos(half), torch.zeros_like(half), torch.zeros_like(half), torch.sin(half)], -1)
    q = quat_multiply(spin, torch.nn.functional.normalize(g.quats, dim=1).expand(frames, -1, -1))
    cams = wg.Cameras.from_rig("table4", width=64, height=48) if cameras else None
    return wg.Rollout(g, x, q, cams, name)


@pytest.mark.parametrize("suffix", [".usd", ".usda", ".usdc"])
def test_usd_values_at_every_time_code(tmp_path, suffix):
    r = spinning_rollout()
    path = wg.export_usd(r, tmp_path / f"rollout{suffix}", fps=24)
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == 24 and stage.GetFramesPerSecond() == 24
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0, r.num_frames - 1)
    prim = stage.GetPrimAtPath("/World/spin/splats")
    assert prim.IsA(UsdVol.ParticleField3DGaussianSplat)
    pos = UsdVol.ParticleFieldPositionAttributeAPI(prim).GetPositionsAttr()
    rot = UsdVol.ParticleFieldOrientationAttributeAPI(prim).GetOrientationsAttr()
    assert list(pos.GetTimeSamples()) == list(range(r.num_frames))
    unit = torch.nn.functional.normalize(r.quats, dim=-1)
    for t in range(r.num_frames):
        np.testing.assert_array_equal(np.array(pos.Get(t)), r.positions[t].numpy())
        xyzw = np.array(rot.Get(t))
        np.testing.assert_allclose(xyzw[:, [3, 0, 1, 2]], unit[t].numpy(), atol=1e-7)
    g = r.gaussians
    np.testing.assert_allclose(np.array(UsdVol.ParticleFieldScaleAttributeAPI(prim).GetScalesAttr().Get()),
                               g.scales.numpy(), rtol=1e-7)
    np.testing.assert_allclose(np.array(UsdVol.ParticleFieldOpacityAttributeAPI(prim).GetOpacitiesAttr().Get()),
                               g.opacities.numpy(), rtol=1e-7)
    sh = UsdVol.ParticleFieldSphericalHarmonicsAttributeAPI(prim)
    assert sh.GetRadianceSphericalHarmonicsDegreeAttr().Get() == 3
    np.testing.assert_array_equal(np.array(sh.GetRadianceSphericalHarmonicsCoefficientsAttr().Get()),
                                  g.sh.reshape(-1, 3).numpy())
    np.testing.assert_array_equal(np.array(prim.GetAttribute("warpgs:objectIds").Get()), g.object_ids.numpy())


def test_object_xforms_carry_their_points(tmp_path):
    """Each object's Points under its time-sampled Xform land on the rollout's positions at every frame."""
    r = spinning_rollout()
    path = wg.export_usd(r, tmp_path / "rollout.usdc")
    stage = Usd.Stage.Open(str(path))
    for k in range(3):
        points = UsdGeom.Points(stage.GetPrimAtPath(f"/World/spin/objects/object_{k:02d}/points"))
        local = np.array(points.GetPointsAttr().Get(), dtype=np.float64)
        mine = (r.gaussians.object_ids == k).numpy()
        assert len(local) == mine.sum()
        for t in range(r.num_frames):
            M = np.array(UsdGeom.XformCache(t).GetLocalToWorldTransform(points.GetPrim()))  # row-vector convention
            world = local @ M[:3, :3] + M[3, :3]
            np.testing.assert_allclose(world, r.positions[t][mine].numpy(), atol=1e-5)


@pytest.mark.parametrize("suffix", [".usda", ".usdc"])
def test_read_usd_round_trip(tmp_path, suffix):
    a, b = spinning_rollout(name="a"), spinning_rollout(frames=3, n=20, object_ids="soft", name="b", cameras=False)
    wg.export_usd([a, b], tmp_path / f"two{suffix}")
    back = {r.name: r for r in wg.read_usd(tmp_path / f"two{suffix}")}
    assert sorted(back) == ["a", "b"]
    for orig in (a, b):
        r = back[orig.name]
        assert r.num_frames == orig.num_frames and r.input_frames == orig.input_frames
        torch.testing.assert_close(r.positions, orig.positions, rtol=0, atol=0)
        torch.testing.assert_close(r.quats, torch.nn.functional.normalize(orig.quats, dim=-1), rtol=0, atol=1e-7)
        torch.testing.assert_close(r.gaussians.sh, orig.gaussians.sh, rtol=0, atol=0)
        torch.testing.assert_close(r.gaussians.opacities, orig.gaussians.opacities)
        torch.testing.assert_close(r.gaussians.scales, orig.gaussians.scales)
        assert torch.equal(r.gaussians.object_ids, orig.hard_object_ids)
    assert back["b"].cameras is None
    cams, orig = back["a"].cameras, a.cameras
    assert (cams.width, cams.height, cams.names) == (orig.width, orig.height, orig.names)
    torch.testing.assert_close(cams.K, orig.K.double(), rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(cams.w2c, orig.w2c.double(), rtol=0, atol=1e-6)
    # The read-back cameras project like the originals.
    uv0, _ = orig.project(a.positions[0])
    uv1, _ = cams.to(dtype=torch.float32).project(a.positions[0])
    torch.testing.assert_close(uv1, uv0, rtol=0, atol=1e-3)


def test_object_transforms_exact_for_rigid_rollouts():
    r = spinning_rollout()
    T = r.object_transforms()
    assert T.shape == (5, 3, 4, 4)
    ids = r.gaussians.object_ids
    x0 = r.positions[0].double()
    for t in range(r.num_frames):
        moved = torch.einsum("nij,nj->ni", T[t, ids, :3, :3], x0) + T[t, ids, :3, 3]
        torch.testing.assert_close(moved, r.positions[t].double(), rtol=0, atol=1e-5)


def test_ply_frames(tmp_path):
    r = spinning_rollout(frames=3)
    paths = wg.export_ply_frames(r, tmp_path / "ply")
    assert [p.name for p in paths] == ["frame_0000.ply", "frame_0001.ply", "frame_0002.ply"]
    for t, p in enumerate(paths):
        g = wg.Gaussians.load(p)
        torch.testing.assert_close(g.means, r.positions[t])
        torch.testing.assert_close(g.quats, r.quats[t])
        torch.testing.assert_close(g.sh, r.gaussians.sh)
        assert torch.equal(g.object_ids, r.gaussians.object_ids)


def test_bad_input(tmp_path):
    r = spinning_rollout()
    with pytest.raises(ValueError, match="path"):
        wg.export_usd(r, tmp_path / "rollout.abc")
    with pytest.raises(ValueError, match="unique"):
        wg.export_usd([r, r], tmp_path / "r.usd")
    with pytest.raises(ValueError, match="fps"):
        wg.export_usd(r, tmp_path / "r.usd", fps=0)
    with pytest.raises(TypeError, match="rollouts"):
        wg.export_usd([], tmp_path / "r.usd")
    with pytest.raises(ValueError, match="positions"):
        wg.Rollout(r.gaussians, r.positions[:, :5], r.quats)
    with pytest.raises(ValueError, match="quats"):
        wg.Rollout(r.gaussians, r.positions, r.quats[:2])
    with pytest.raises(ValueError, match="quats"):
        wg.Rollout(r.gaussians, r.positions, torch.zeros_like(r.quats))
    with pytest.raises(ValueError, match="NaN"):
        wg.Rollout(r.gaussians, r.positions.clone().fill_(float("nan")), r.quats)
    with pytest.raises(ValueError, match="name"):
        wg.Rollout(r.gaussians, r.positions, r.quats, name="scene 1")
    with pytest.raises(ValueError, match="one scene"):
        wg.Rollout(wg.Gaussians.pack([r.gaussians, r.gaussians]), r.positions.repeat(1, 2, 1), r.quats.repeat(1, 2, 1))
    with pytest.raises(ValueError, match="does not exist"):
        wg.read_usd(tmp_path / "missing.usd")
    (tmp_path / "empty.usda").write_text("#usda 1.0\n")
    with pytest.raises(ValueError, match="no ParticleField3DGaussianSplat"):
        wg.read_usd(tmp_path / "empty.usda")
    assert not list(tmp_path.glob(".r.usd*")), "a failed export left a temporary file"


def test_export_cli(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    make_fixture_run(run)
    out = tmp_path / "rollout.usda"
    cmd = [sys.executable, "-m", "warpgs.export", "--run", str(run), "--scene", "scene_00000", "--out", str(out),
           "--steps", "2", "--ply-dir", str(tmp_path / "ply")]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    r, = wg.read_usd(out)
    assert r.name == "scene_00000" and r.num_frames == 5 and r.input_frames == 3
    assert r.cameras is not None and len(r.cameras) == 4
    assert len(list((tmp_path / "ply" / "scene_00000").glob("frame_*.ply"))) == 5
    bad = subprocess.run(cmd[:6] + ["nope", "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert bad.returncode != 0 and "no 'nope'" in bad.stderr


@pytest.mark.parametrize("device", DEVICES)
def test_export_from_device_tensors(tmp_path, device):
    r = spinning_rollout()
    on_device = wg.Rollout(r.gaussians.to(device), r.positions.to(device), r.quats.to(device), r.cameras, r.name)
    torch.testing.assert_close(on_device.object_transforms(), r.object_transforms(), rtol=0, atol=1e-9)
    wg.export_usd(on_device, tmp_path / "r.usdc")
    back, = wg.read_usd(tmp_path / "r.usdc")
    torch.testing.assert_close(back.positions, r.positions, rtol=0, atol=0)
