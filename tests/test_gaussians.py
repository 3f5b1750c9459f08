import numpy as np
import pytest
import torch
from conftest import DEVICES, random_gaussians

import warpgs as wg
from warpgs.formats.plyfile import read_ply
from warpgs.utils.checks import trusted_values
from warpgs.utils.conventions import SH_C0


def assert_same(a: wg.Gaussians, b: wg.Gaussians):
    for name in ("means", "quats", "log_scales", "logit_opacities", "sh", "object_ids", "offsets"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype, name
            assert torch.equal(x.cpu(), y.cpu()), name


def test_fields_and_derived_quantities():
    g = random_gaussians(20, sh_degree=2, object_ids="hard")
    assert len(g) == 20 and g.sh_degree == 2 and g.num_scenes == 1
    assert torch.allclose(g.scales, g.log_scales.exp())
    assert torch.allclose(g.opacities, torch.sigmoid(g.logit_opacities))
    assert torch.allclose(g.rotations.norm(dim=1), torch.ones(20))
    assert g.num_objects == int(g.object_ids.max()) + 1
    assert random_gaussians(5, object_ids="soft").num_objects == 3
    assert "N=20" in repr(g) and "hard" in repr(g)


@pytest.mark.parametrize("field,value,err,match", [
    ("means", torch.zeros(4, 2), ValueError, "means: expected shape"),
    ("means", torch.zeros(4, 3, dtype=torch.int32), TypeError, "means: expected float32"),
    ("quats", torch.ones(4, 3), ValueError, "quats: expected shape"),
    ("quats", torch.zeros(4, 4), ValueError, "quats: .*zero norm"),
    ("log_scales", torch.zeros(4, 3, dtype=torch.float64), TypeError, "log_scales: expected dtype"),
    ("logit_opacities", torch.zeros(4, 1), ValueError, "logit_opacities: expected shape"),
    ("sh", torch.zeros(4, 5, 3), ValueError, "sh: expected 1, 4, 9 or 16"),
    ("sh", torch.zeros(3, 1, 3), ValueError, "sh: expected shape"),
    ("means", torch.tensor([[0.0, float("nan"), 0]] * 4), ValueError, "means: contains NaN"),
    ("sh", torch.full((4, 1, 3), float("inf")), ValueError, "sh: contains NaN"),
    ("object_ids", torch.zeros(4, dtype=torch.int32), TypeError, "object_ids: hard ids must be int64"),
    ("object_ids", torch.tensor([0, 1, -1, 0]), ValueError, "object_ids: hard ids must be >= 0"),
    ("object_ids", torch.zeros(3, dtype=torch.int64), ValueError, "object_ids: expected shape"),
    ("object_ids", torch.full((4, 2), 0.7), ValueError, "object_ids: every row of soft ids must sum to 1"),
    ("object_ids", torch.tensor([[1.5, -0.5]] * 4), ValueError, "object_ids: soft ids must be finite and >= 0"),
    ("object_ids", torch.zeros(4, 2, 2), ValueError, "object_ids: expected \\(N,\\) hard"),
    ("offsets", torch.tensor([0, 5]), ValueError, "offsets: must start at 0, end at N=4"),
    ("offsets", torch.tensor([0, 3, 2, 4]), ValueError, "offsets: .*never decrease"),
    ("offsets", torch.tensor([4]), ValueError, "offsets: expected int64 of shape"),
    ("offsets", torch.tensor([0.0, 4.0]), ValueError, "offsets: expected int64"),
])
def test_validation_names_the_bad_field(field, value, err, match):
    fields = dict(means=torch.zeros(4, 3), quats=torch.tensor([[1.0, 0, 0, 0]] * 4), log_scales=torch.zeros(4, 3),
                  logit_opacities=torch.zeros(4), sh=torch.zeros(4, 1, 3))
    fields[field] = value
    with pytest.raises(err, match=match):
        wg.Gaussians(**fields)


@pytest.mark.parametrize("field,value", [
    ("quats", torch.zeros(4, 4)),
    ("means", torch.tensor([[0.0, float("nan"), 0]] * 4)),
    ("sh", torch.full((4, 1, 3), float("inf"))),
    ("object_ids", torch.tensor([0, 1, -1, 0])),
    ("object_ids", torch.full((4, 2), 0.7)),
    ("offsets", torch.tensor([0, 3, 2, 4])),
])
def test_trusted_values_skip_the_value_checks_only(field, value):
    """Inside trusted_values() construction reads nothing back (a hot loop on its own tensors);
    shapes and dtypes are still checked."""
    fields = dict(means=torch.zeros(4, 3), quats=torch.tensor([[1.0, 0, 0, 0]] * 4), log_scales=torch.zeros(4, 3),
                  logit_opacities=torch.zeros(4), sh=torch.zeros(4, 1, 3))
    with trusted_values():
        g = wg.Gaussians(**{**fields, field: value})
        assert getattr(g, field) is value
        with pytest.raises(ValueError, match="means: expected shape"):
            wg.Gaussians(**{**fields, field: value, "means": torch.zeros(4, 2)})
    with pytest.raises(ValueError):
        wg.Gaussians(**{**fields, field: value})


def test_non_tensor_inputs_are_refused_and_numpy_accepted():
    g = random_gaussians(3)
    with pytest.raises(TypeError, match="means: expected a torch.Tensor or numpy.ndarray"):
        g.replace(means=[[0, 0, 0]] * 3)
    assert isinstance(g.replace(means=np.zeros((3, 3), np.float32)).means, torch.Tensor)
    with pytest.raises(TypeError, match="replace: unknown fields"):
        g.replace(colours=None)


def test_empty_scene_is_valid_but_refused_where_points_are_needed():
    g = wg.Gaussians(torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, 1, 3))
    assert len(g) == 0 and g.num_objects == 0
    with pytest.raises(ValueError, match="empty"):
        g.require_nonempty()
    packed = wg.Gaussians.pack([random_gaussians(3, sh_degree=0), g])
    with pytest.raises(ValueError, match=r"packed scenes \[1\] are empty"):
        packed.require_nonempty()


def test_pack_and_unpack_round_trip():
    scenes = [random_gaussians(n, seed=n, object_ids="hard") for n in (3, 7, 5)]
    packed = wg.Gaussians.pack(scenes)
    assert packed.num_scenes == 3 and len(packed) == 15
    assert packed.offsets.tolist() == [0, 3, 10, 15]
    assert packed.scene_ids().tolist() == [0] * 3 + [1] * 7 + [2] * 5
    for a, b in zip(scenes, packed.scenes()):
        assert_same(a, b)
    assert_same(packed.scene(-1), scenes[-1])
    with pytest.raises(IndexError):
        packed.scene(3)


@pytest.mark.parametrize("bad,match", [
    ([], "expected at least one"),
    ([random_gaussians(3, sh_degree=0), random_gaussians(3, sh_degree=1)], "sh degree"),
    ([random_gaussians(3, object_ids="hard"), random_gaussians(3)], "object_ids kind"),
    ([random_gaussians(2)] * 2 + ["x"], "expected Gaussians"),
])
def test_pack_refuses_mismatched_scenes(bad, match):
    with pytest.raises((ValueError, TypeError), match=match):
        wg.Gaussians.pack(bad)
    with pytest.raises(ValueError, match="already packed"):
        wg.Gaussians.pack([wg.Gaussians.pack([random_gaussians(2)])])


@pytest.mark.parametrize("device", DEVICES)
def test_device_and_dtype_moves(device):
    g = random_gaussians(10, object_ids="soft")
    moved = g.to(device, dtype=torch.float64)
    assert moved.device.type == device and moved.dtype == torch.float64 and moved.object_ids.dtype == torch.float64
    back = moved.to("cpu", dtype=torch.float32)
    assert torch.allclose(back.means, g.means) and torch.allclose(back.object_ids, g.object_ids)
    packed = wg.Gaussians.pack([g, g]).to(device)
    assert packed.offsets.device.type == device
    if device == "cuda":
        with pytest.raises(ValueError, match="quats: on device"):
            g.replace(quats=g.quats.cuda())


@pytest.mark.parametrize("suffix", [".ply", ".npz"])
@pytest.mark.parametrize("sh_degree", [0, 1, 2, 3])
@pytest.mark.parametrize("ids", [None, "hard", "soft"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_file_round_trips_are_lossless(tmp_path, suffix, sh_degree, ids, dtype):
    g = random_gaussians(33, sh_degree=sh_degree, object_ids=ids, dtype=dtype)
    g.save(tmp_path / f"g{suffix}")
    assert_same(g, wg.Gaussians.load(tmp_path / f"g{suffix}"))


def test_npz_keeps_packed_offsets(tmp_path):
    packed = wg.Gaussians.pack([random_gaussians(3), random_gaussians(4, seed=1)])
    packed.save(tmp_path / "p.npz")
    assert_same(packed, wg.Gaussians.load(tmp_path / "p.npz"))
    with pytest.raises(ValueError, match="a .ply holds one scene"):
        packed.save(tmp_path / "p.ply")


def test_ply_has_the_standard_3dgs_layout(tmp_path):
    g = random_gaussians(6, sh_degree=3)
    g.save(tmp_path / "g.ply")
    header = (tmp_path / "g.ply").read_bytes().split(b"end_header")[0].decode()
    assert "format binary_little_endian 1.0" in header and "element vertex 6" in header
    props = [ln.split()[2] for ln in header.splitlines() if ln.startswith("property")]
    expected = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(45)]
                + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])
    assert props == expected
    cols = read_ply(tmp_path / "g.ply")
    # Channel-major higher bands, as the reference 3DGS code writes them: f_rest_{c*15+j} = sh[:, 1+j, c].
    assert np.array_equal(cols["f_rest_16"], g.sh[:, 2, 1].numpy())
    assert np.array_equal(cols["f_rest_14"], g.sh[:, 15, 0].numpy())


def test_npz_has_the_paper_layout(tmp_path):
    g = random_gaussians(5, sh_degree=3)
    g.save(tmp_path / "params_coarse.npz")
    with np.load(tmp_path / "params_coarse.npz") as d:
        shapes = {k: d[k].shape for k in d.files}
        rgb = d["rgb_colors"][0]
    assert shapes == {"means3D": (1, 5, 3), "unnorm_rotations": (1, 5, 4), "log_scales": (1, 5, 3),
                      "logit_opacities": (1, 5, 1), "shs": (1, 5, 16, 3), "rgb_colors": (1, 5, 3)}
    assert np.allclose(rgb, np.clip(SH_C0 * g.sh[:, 0].numpy() + 0.5, 0, 1))


def test_reads_the_fixture_scene_unchanged(fixture_scene):
    path = fixture_scene / "gs" / "35" / "params_coarse.npz"
    g = wg.Gaussians.load(path)
    with np.load(path) as d:
        assert torch.equal(g.means, torch.from_numpy(d["means3D"][0]))
        assert torch.equal(g.logit_opacities, torch.from_numpy(d["logit_opacities"][0, :, 0]))
    assert len(g) == 600 and g.sh_degree == 3 and g.dtype == torch.float32


def test_npz_without_time_axis_and_colour_only(tmp_path):
    n = 4
    rgb = np.random.rand(n, 3).astype(np.float32)
    np.savez(tmp_path / "a.npz", means3D=np.zeros((n, 3), np.float32),
             unnorm_rotations=np.tile([1, 0, 0, 0], (n, 1)).astype(np.float32),
             log_scales=np.zeros((n, 3), np.float32), logit_opacities=np.zeros((n, 1), np.float32), rgb_colors=rgb)
    g = wg.Gaussians.load(tmp_path / "a.npz")
    assert g.sh_degree == 0 and np.allclose(SH_C0 * g.sh[:, 0].numpy() + 0.5, rgb, atol=1e-6)


@pytest.mark.parametrize("mutate,match", [
    (lambda a: a.pop("log_scales"), "missing keys \\['log_scales'\\]"),
    (lambda a: a.update(means3D=np.zeros((2, 4, 3), np.float32)), "means3D has 2 time steps"),
    (lambda a: a.update(shs=np.zeros((4, 16), np.float32)), "shs has shape"),
    (lambda a: a.update(means3D=np.zeros((1, 4, 3), np.int32)), "means3D has dtype int32"),
    (lambda a: a.update(means3D=np.full((1, 4, 3), np.nan, np.float32)), "means: contains NaN"),
    (lambda a: a.update(unnorm_rotations=np.zeros((1, 5, 4), np.float32)), "quats: expected shape"),
    (lambda a: a.update(means3D=np.array({"a": 1}, dtype=object)), "hold pickled objects"),
])
def test_bad_npz_names_file_and_field(tmp_path, mutate, match):
    n = 4
    arrays = dict(means3D=np.zeros((1, n, 3), np.float32),
                  unnorm_rotations=np.tile([1, 0, 0, 0], (1, n, 1)).astype(np.float32),
                  log_scales=np.zeros((1, n, 3), np.float32), logit_opacities=np.zeros((1, n, 1), np.float32),
                  shs=np.zeros((1, n, 16, 3), np.float32))
    mutate(arrays)
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(ValueError, match=match) as info:
        wg.Gaussians.load(tmp_path / "bad.npz")
    assert "bad.npz" in str(info.value)


def test_bad_ply_files(tmp_path):
    g = random_gaussians(10)
    g.save(tmp_path / "g.ply")
    data = (tmp_path / "g.ply").read_bytes()
    (tmp_path / "trunc.ply").write_bytes(data[:-7])
    with pytest.raises(ValueError, match="trunc.ply: truncated"):
        wg.Gaussians.load(tmp_path / "trunc.ply")
    (tmp_path / "huge.ply").write_bytes(data.replace(b"element vertex 10", b"element vertex 99999999999"))
    with pytest.raises(ValueError, match="truncated"):
        wg.Gaussians.load(tmp_path / "huge.ply")
    (tmp_path / "nomagic.ply").write_bytes(b"xyz" + data)
    with pytest.raises(ValueError, match="not a PLY file"):
        wg.Gaussians.load(tmp_path / "nomagic.ply")
    (tmp_path / "noend.ply").write_bytes(b"ply\n" + b"comment x\n" * 10000)
    with pytest.raises(ValueError, match="no 'end_header'"):
        wg.Gaussians.load(tmp_path / "noend.ply")
    (tmp_path / "pts.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
                                       b"property float z\nend_header\n0 0 0\n")
    with pytest.raises(ValueError, match="not a 3D Gaussian Splatting .ply, missing properties"):
        wg.Gaussians.load(tmp_path / "pts.ply")
    with pytest.raises(ValueError, match="unknown suffix"):
        wg.Gaussians.load(tmp_path / "g.obj")
    with pytest.raises(ValueError, match="unknown suffix"):
        g.save(tmp_path / "g.txt")


def test_ascii_and_big_endian_ply(tmp_path):
    header = ("ply\nformat {fmt} 1.0\nelement vertex 2\n" + "".join(
        f"property float {p}\n" for p in ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0",
                                          "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]) + "end_header\n")
    rows = np.array([[0.1, 0.2, 0.3, 1, 2, 3, 0.5, -3, -3, -3, 1, 0, 0, 0],
                     [0.4, 0.5, 0.6, 4, 5, 6, 0.7, -4, -4, -4, 0, 1, 0, 0]], np.float32)
    (tmp_path / "a.ply").write_text(header.format(fmt="ascii") + "\n".join(" ".join(map(str, r)) for r in rows) + "\n")
    (tmp_path / "b.ply").write_bytes(header.format(fmt="binary_big_endian").encode() + rows.astype(">f4").tobytes())
    for name in ("a.ply", "b.ply"):
        g = wg.Gaussians.load(tmp_path / name)
        assert np.allclose(g.means.numpy(), rows[:, :3]) and np.allclose(g.sh[:, 0].numpy(), rows[:, 3:6])


def test_writes_are_atomic(tmp_path, monkeypatch):
    g = random_gaussians(8)
    target = tmp_path / "g.npz"
    g.save(target)
    before = target.read_bytes()

    def broken_savez(path, **arrays):
        with open(path, "wb") as f:
            f.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", broken_savez)
    with pytest.raises(OSError, match="disk full"):
        random_gaussians(9, seed=3).save(target)
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.npz"]


def test_pack_soft_ids_of_different_object_counts_pads_with_zero_membership():
    a, b = random_gaussians(10, object_ids="soft", seed=1), random_gaussians(8, seed=2)
    b = b.replace(object_ids=torch.softmax(torch.randn(8, 5), 1))
    packed = wg.Gaussians.pack([a, b])
    assert packed.object_ids.shape == (18, 5)
    assert torch.equal(packed.object_ids[:10, :3], a.object_ids) and not packed.object_ids[:10, 3:].any()
    torch.testing.assert_close(packed.object_ids.sum(1), torch.ones(18))
