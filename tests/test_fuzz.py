"""Every reader fuzzed: damaged or hostile files give a ValueError naming the file, never another crash.

Each property is: reading the mutated file either succeeds with valid data (the mutation was
harmless) or raises ValueError whose message names the file. Any other exception, a hang or a
huge allocation fails the test (absurd counts must be refused before anything is allocated).
"""

import io
import json
import math
import os
import pickle
import shutil
import struct
import tempfile
import tracemalloc
import zipfile
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from conftest import FIXTURE_SCENE, random_gaussians
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from numpy._core.multiarray import _reconstruct

import warpgs as wg
from warpgs.data import Scene, load_npz
from warpgs.formats import npzfile
from warpgs.formats.imagefile import png_size, read_png

# WARPGS_FUZZ_EXAMPLES=2000 for a long local fuzzing session (fresh random examples each run);
# the default 40 per property keeps CI quick and, derandomised, the same on every run.
FUZZ = settings(max_examples=int(os.environ.get("WARPGS_FUZZ_EXAMPLES", 40)), deadline=None,
                derandomize="WARPGS_FUZZ_EXAMPLES" not in os.environ,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


def _clean(read, path: Path):
    """Run a reader; a ValueError must name the file. Returns the result or None."""
    try:
        return read(path)
    except ValueError as e:
        assert path.name in str(e), f"error does not name {path.name}: {e}"
        return None


@pytest.fixture(scope="module")
def work():
    with tempfile.TemporaryDirectory() as d:
        yield Path(d)


# -- byte-level damage: truncation, overwritten bytes, absurd header numbers -------------------
byte_damage = st.one_of(
    st.tuples(st.just("truncate"), st.floats(0, 1)),
    st.tuples(st.just("overwrite"), st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)), min_size=1, max_size=8)),
)


def _damage(data: bytes, how) -> bytes:
    kind, arg = how
    if kind == "truncate":
        return data[: int(arg * len(data))]
    out = bytearray(data)
    for where, value in arg:
        out[min(int(where * len(out)), len(out) - 1)] = value
    return bytes(out)


@pytest.fixture(scope="module")
def ply_bytes(work):
    path = work / "valid.ply"
    random_gaussians(20, object_ids="hard").save(path)
    return path.read_bytes()


@FUZZ
@given(how=byte_damage)
def test_ply_byte_damage(work, ply_bytes, how):
    path = work / "damaged.ply"
    path.write_bytes(_damage(ply_bytes, how))
    _clean(wg.Gaussians.load, path)


@FUZZ
@given(count=st.one_of(st.integers(0, 100), st.integers(2**31, 2**63)),
       prop=st.sampled_from(["float", "double", "uchar", "int", "short", "list uchar int", "float16", "vec3"]),
       fmt=st.sampled_from(["binary_little_endian", "binary_big_endian", "ascii", "binary_middle_endian"]))
def test_ply_header_lies(work, ply_bytes, count, prop, fmt):
    """Wrong vertex counts (up to 2^63), property types and formats in an otherwise valid file."""
    header, body = ply_bytes.split(b"end_header\n", 1)
    header = header.decode()
    header = header.replace("element vertex 20", f"element vertex {count}")
    header = header.replace("property float y", f"property {prop} y")
    header = header.replace("format binary_little_endian", f"format {fmt}")
    path = work / "lying.ply"
    path.write_bytes(header.encode() + b"end_header\n" + body)
    g = _clean(wg.Gaussians.load, path)
    if g is not None:
        assert len(g) <= count


# -- .npz: every key's dtype, shape, count and values -------------------------------------------
@pytest.fixture(scope="module")
def npz_arrays(work):
    path = work / "valid.npz"
    random_gaussians(20).save(path)
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


npz_damage = st.sampled_from(["drop", "int", "bool", "complex", "string", "fewer", "ndim+", "ndim-", "nan", "inf",
                              "two_steps", "empty"])


@FUZZ
@given(key=st.sampled_from(["means3D", "unnorm_rotations", "log_scales", "logit_opacities", "shs"]), how=npz_damage)
def test_npz_field_damage(work, npz_arrays, key, how):
    arrays = dict(npz_arrays)
    a = arrays[key]
    if how == "drop":
        del arrays[key]
    elif how in ("int", "bool", "complex"):
        arrays[key] = a.astype({"int": np.int32, "bool": bool, "complex": np.complex64}[how])
    elif how == "string":
        arrays[key] = np.full(a.shape, "x")
    elif how == "fewer":
        arrays[key] = a[:, :-3]
    elif how == "ndim+":
        arrays[key] = a[..., None]
    elif how == "ndim-":
        arrays[key] = a.reshape(-1)
    elif how in ("nan", "inf"):
        arrays[key] = a.copy()
        arrays[key].reshape(-1)[0] = np.nan if how == "nan" else np.inf
    elif how == "two_steps":
        arrays[key] = np.concatenate([a, a])
    else:
        arrays[key] = a[:, :0]
    path = work / "damaged.npz"
    np.savez(path, **arrays)
    g = _clean(wg.Gaussians.load, path)
    if g is not None:  # only harmless changes load (e.g. an empty scene, or bool/int widened sensibly)
        assert all(torch.isfinite(t).all() for t in (g.means, g.quats, g.log_scales, g.logit_opacities, g.sh))


@FUZZ
@given(how=byte_damage)
def test_npz_byte_damage(work, how):
    src = FIXTURE_SCENE / "gs" / "35" / "params_coarse.npz"
    path = work / "params_coarse.npz"
    path.write_bytes(_damage(src.read_bytes(), how))
    _clean(wg.Gaussians.load, path)
    ids = work / "gs_soft_ids_coarse.npz"
    ids.write_bytes(_damage((FIXTURE_SCENE / "gs" / "35" / "gs_soft_ids_coarse.npz").read_bytes(), how))
    _clean(load_npz, ids)


# -- camera_meta.json: any JSON in any field ------------------------------------------------------
json_values = st.recursive(st.none() | st.booleans() | st.integers(-10**12, 10**12) | st.floats() | st.text(max_size=5),
                           lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=3), inner,
                                                                                        max_size=3), max_leaves=20)


@FUZZ
@given(key=st.sampled_from(["h", "w", "k", "w2c", "cam_id"]), value=json_values)
def test_camera_meta_any_value(work, key, value):
    meta = json.loads((FIXTURE_SCENE / "camera_meta.json").read_text())
    meta[key] = value
    path = work / "camera_meta.json"
    path.write_text(json.dumps(meta))
    cams = _clean(wg.Cameras.from_json, path)
    if cams is not None:
        assert torch.isfinite(cams.K).all() and torch.isfinite(cams.w2c).all()


@FUZZ
@given(how=byte_damage)
def test_camera_meta_byte_damage(work, how):
    path = work / "camera_meta.json"
    path.write_bytes(_damage((FIXTURE_SCENE / "camera_meta.json").read_bytes(), how))
    _clean(wg.Cameras.from_json, path)


# -- images: rgb, seg (label or colour) and depth PNGs -------------------------------------------
@pytest.fixture(scope="module")
def scene_copy(work):
    dst = work / "scene_00000"
    shutil.copytree(FIXTURE_SCENE, dst)
    return dst


image_damage = st.sampled_from(["wider", "taller", "gray", "rgba", "uint16", "uint8", "truncated", "not_png",
                                "labels_big"])


def _write_damaged(path: Path, original: np.ndarray, how: str) -> None:
    h, w = original.shape[:2]
    if how == "truncated":
        path.write_bytes(cv2.imencode(".png", original)[1].tobytes()[:40])
        return
    if how == "not_png":
        path.write_bytes(b"GIF89a nothing to see")
        return
    img = {"wider": lambda: np.zeros((h, w + 1) + original.shape[2:], original.dtype),
           "taller": lambda: np.zeros((h + 2, w) + original.shape[2:], original.dtype),
           "gray": lambda: np.zeros((h, w), np.uint8),
           "rgba": lambda: np.zeros((h, w, 4), np.uint8),
           "uint16": lambda: np.zeros((h, w, 3), np.uint16),
           "uint8": lambda: np.zeros((h, w), np.uint8),
           "labels_big": lambda: np.full((h, w), 200, np.uint8)}[how]()
    assert cv2.imwrite(str(path), img)


@FUZZ
@given(kind=st.sampled_from(["rgb", "seg", "depth"]), cam=st.integers(0, 3), how=image_damage)
def test_image_damage(scene_copy, kind, cam, how):
    scene = Scene(scene_copy)
    name = scene.cameras.names[cam]
    path = scene_copy / kind / name / scene.rgb_files[cam][4].name
    original = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    backup = path.read_bytes()
    try:
        _write_damaged(path, original, how)
        read = {"rgb": scene.images, "seg": scene.labels, "depth": scene.depth}[kind]
        out = _clean(lambda p: read(4), path)
        if out is not None:
            h, w = scene.cameras.height, scene.cameras.width
            assert tuple(out.shape[1:3]) == (h, w)
            if kind == "seg":
                assert int(out.max()) <= scene.num_objects
    finally:
        path.write_bytes(backup)


# -- layouts: frames missing from rgb/, seg/ or gs/ ------------------------------------------------
@FUZZ
@given(kind=st.sampled_from(["rgb", "seg", "gs"]), cam=st.integers(0, 3), frame=st.integers(0, 30))
def test_mismatched_frame_numbers(work, kind, cam, frame):
    dst = work / "layout" / "scene_00000"
    shutil.rmtree(dst.parent, ignore_errors=True)
    shutil.copytree(FIXTURE_SCENE, dst)
    scene = Scene(dst)
    if kind == "gs":
        victim = scene.gs_folder(min(frame, scene.num_gs_frames - 1))
        shutil.rmtree(victim)
    else:
        files = sorted((dst / kind / scene.cameras.names[cam]).glob("*.png"))
        files[min(frame, len(files) - 1)].unlink()
    try:
        Scene(dst)
    except ValueError as e:
        assert str(dst) in str(e)
    else:
        pytest.fail(f"removing a {kind} frame went unnoticed")


# -- USD rollouts: text damage in a .usda ---------------------------------------------------------
@FUZZ
@given(how=byte_damage)
def test_usd_damage(work, how):
    pytest.importorskip("pxr")
    path = work / "valid.usda"
    if not path.exists():
        g = random_gaussians(6, object_ids="hard")
        wg.export_usd(wg.Rollout(g, g.means.expand(3, -1, -1), g.quats.expand(3, -1, -1), name="s"), path)
    damaged = work / "damaged.usda"
    damaged.write_bytes(_damage(path.read_bytes(), how))
    rollouts = _clean(wg.read_usd, damaged)
    if rollouts is not None:
        assert all(torch.isfinite(r.positions).all() for r in rollouts)


# -- bounded reading: no array larger than its file's data, whatever its header or pickle says -----
def _npy_entry(header: dict, body: bytes) -> bytes:
    h = io.BytesIO()
    np.lib.format.write_array_header_1_0(h, header)
    return h.getvalue() + body


def _write_npz(path: Path, entries: dict, compress: bool = False) -> None:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED) as z:
        for name, data in entries.items():
            z.writestr(name + ".npy", data)


def _peak_bytes(read, path: Path):
    """``_clean(read, path)`` and the most memory Python and numpy allocated meanwhile."""
    tracemalloc.start()
    try:
        out = _clean(read, path)
        return out, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


_MB = 1 << 20
shapes = st.lists(st.one_of(st.integers(0, 40), st.integers(2**20, 2**40), st.integers(2**61, 2**63 - 1)),
                  max_size=4).map(tuple)
small_shapes = st.lists(st.integers(0, 8), max_size=3).map(tuple)
dtypes = st.sampled_from(["<f4", "<f8", "|u1", "<i8", "|b1", "<c16", "|S7", "|V3", "<U2",
                          "[('a', '<f4'), ('b', '|u1')]", "[('a', '<f4', (1000, 1000))]", "[('m', '<f8', (2, 3))]"])


@FUZZ
@given(shape=st.one_of(small_shapes, shapes), descr=dtypes, fortran=st.booleans(),
       data_bytes=st.one_of(st.just("exact"), st.integers(0, 4096)), compress=st.booleans())
def test_npz_header_shape_and_dtype_lies(work, shape, descr, fortran, data_bytes, compress):
    """Any shape (up to 2^63 per axis) and dtype over any amount of data: an array whose bytes the entry
    holds, or a ValueError before anything near the declared size is allocated."""
    dtype = np.dtype(eval(descr) if descr[0] == "[" else descr)
    if data_bytes == "exact":
        data_bytes = min(math.prod(shape) * dtype.itemsize, 4096)
    path = work / "lying_header.npz"
    body = np.random.default_rng(data_bytes).integers(0, 256, data_bytes, dtype=np.uint8).tobytes()
    _write_npz(path, {"a": _npy_entry({"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": fortran,
                                      "shape": shape}, body)}, compress)
    out, peak = _peak_bytes(load_npz, path)
    event("read" if out is not None else "refused")
    assert peak < 2 * data_bytes + _MB
    if out is not None:
        a = out["a"]
        assert a.shape == shape and a.dtype == dtype and a.nbytes <= data_bytes


class _Pickled:
    """Pickles as numpy's array pickles do: ``_reconstruct(ndarray, placeholder, b"b")`` then ``state``."""

    def __init__(self, placeholder, state):
        self.placeholder, self.state = placeholder, state

    def __reduce__(self):
        return _reconstruct, (np.ndarray, self.placeholder, b"b"), self.state


def _filling(shape: tuple, dtype: np.dtype, held):
    """``held`` bytes (or objects, for an object array); "exact": what ``shape`` needs, if that is small."""
    if held == "exact":
        held = math.prod(shape) * (1 if dtype.hasobject else dtype.itemsize)
        held = held if held <= 4096 else 7
    return [0] * held if dtype.hasobject else bytes(held)


@FUZZ
@given(placeholder=st.one_of(st.just((0,)), st.just((0,)), shapes), shape=st.one_of(small_shapes, shapes),
       descr=st.sampled_from(["<f4", "|u1", "<i8", "|O", "('<f4', (1000, 1000))"]),
       held=st.one_of(st.just("exact"), st.integers(0, 64)), wrap=st.sampled_from(["top", "in_dict", "in_list"]))
def test_pickled_array_shapes_against_the_data_they_carry(work, placeholder, shape, descr, held, wrap):
    """numpy's array reconstruction with any placeholder and __setstate__ shape over any amount of data
    (bytes, or a list of objects for object arrays), as the file's array or inside it: exactly that
    data, or a ValueError, never an uninitialised array of the declared size (nor numpy's crash on a
    short object list)."""
    dtype = np.dtype(eval(descr) if descr[0] == "(" else descr)
    data = _filling(shape, dtype, held)
    value = _Pickled(placeholder, (1, shape, dtype, False, data))
    header = {"descr": "|O", "fortran_order": False, "shape": shape}
    if wrap != "top":  # np.save's 0-d object array holding a dict, or a (1,) one holding the array
        header["shape"] = () if wrap == "in_dict" else (1,)
        value = _Pickled((0,), (1, header["shape"], np.dtype(object), False, [{"x": value} if wrap == "in_dict"
                                                                               else value]))
    path = work / "gaussian_ids_to_object_ids.npz"
    _write_npz(path, {"a": _npy_entry(header, pickle.dumps(value, protocol=3))})
    out, peak = _peak_bytes(load_npz, path)
    event("read" if out is not None else "refused")
    assert peak < 64 * len(data) + _MB
    if out is not None:
        a = {"top": lambda v: v, "in_dict": lambda v: v["x"], "in_list": lambda v: v[0]}[wrap](out["a"])
        assert placeholder == (0,)
        if wrap == "top" and shape == ():  # the object a 0-d object array holds
            assert dtype.hasobject and a == 0
        else:
            assert a.shape == shape and a.dtype == dtype
        assert math.prod(shape) * (1 if dtype.hasobject else dtype.itemsize) == len(data)


def _opcodes(*parts: bytes) -> bytes:
    return b"\x80\x02" + b"".join(parts) + b"."


def _args(*args) -> bytes:
    return pickle.dumps(args, protocol=2)[2:-1]  # the tuple's opcodes, without PROTO and STOP


@pytest.mark.parametrize("payload", [
    _opcodes(b"cnumpy\nndarray\n", _args((600, 4, 200000), "b"), b"R"),  # ndarray(shape) by REDUCE
    _opcodes(b"cnumpy\nndarray\n", _args((600, 4, 200000),), b"\x81"),  # ... by NEWOBJ
    _opcodes(b"cbuiltins\nbytes\n", _args(300 * _MB), b"R"),  # bytes(n): n zero bytes from a few
])
def test_tiny_pickles_cannot_allocate(tmp_path, payload):
    """Pickle opcodes that would make a huge array or bytes object from a few bytes are refused."""
    path = tmp_path / "obj_poses.npz"
    _write_npz(path, {"a": _npy_entry({"descr": "|O", "fortran_order": False, "shape": ()}, payload)})
    out, peak = _peak_bytes(load_npz, path)
    assert out is None and peak < _MB


def test_issue_30_reproduction_is_refused(tmp_path):
    """The issue's 94-byte pickle that became a 0.48 GB uninitialised array."""
    class Huge:
        def __reduce__(self):
            return _reconstruct, (np.ndarray, (600, 4, 200000), b"b")

    path = tmp_path / "r.npz"
    _write_npz(path, {"gaussian_ids_to_object_ids": _npy_entry({"descr": "|O", "fortran_order": False, "shape": ()},
                                                               pickle.dumps(Huge(), protocol=4))})
    with pytest.raises(ValueError, match=r"r.npz: key 'gaussian_ids_to_object_ids': refusing _reconstruct"):
        load_npz(path)


def _declare_sizes(path: Path, entries: dict, file_size: int | None, compress: bool) -> None:
    """An archive of ``entries`` whose central directory claims ``file_size`` bytes for each (None: the truth)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED) as z:
        for name, data in entries.items():
            z.writestr(name + ".npy", data)
        for info in z.infolist():
            info.file_size = info.file_size if file_size is None else file_size


@FUZZ
@given(count=st.integers(1, 5), claimed=st.one_of(st.none(), st.integers(0, 10_000), st.integers(2**20, 2**32 - 1)),
       compress=st.booleans())
def test_npz_declared_sizes_are_checked_against_the_archive(work, count, claimed, compress):
    """Entries claiming more uncompressed bytes than their compressed bytes can hold (a zip bomb's
    central directory), or more than the limits, are refused before any is read."""
    arrays = {f"a{i}": np.arange(100, dtype=np.float32) for i in range(count)}
    entries = {}
    for name, a in arrays.items():
        buf = io.BytesIO()
        np.lib.format.write_array(buf, a)
        entries[name] = buf.getvalue()
    path = work / "bomb.npz"
    _declare_sizes(path, entries, claimed, compress)
    out, peak = _peak_bytes(load_npz, path)
    event("read" if out is not None else "refused")
    assert peak < _MB
    if out is not None:
        assert all(np.array_equal(out[k], arrays[k]) for k in arrays)


def test_npz_limits_per_array_and_per_file(tmp_path, monkeypatch):
    """MAX_ARRAY_BYTES bounds one array, MAX_NPZ_BYTES all of a file's arrays together, both from the
    sizes the archive declares (a zip bomb: 3 MB of zeros in 9 KB) before anything is decompressed."""
    path = tmp_path / "bomb.npz"
    np.savez_compressed(path, a=np.zeros(_MB, np.uint8), b=np.zeros(_MB, np.uint8), c=np.zeros(_MB, np.uint8))
    assert path.stat().st_size < 10_000 and set(load_npz(path)) == {"a", "b", "c"}
    monkeypatch.setattr(npzfile, "MAX_NPZ_BYTES", 2 * _MB + 1000)
    out, peak = _peak_bytes(load_npz, path)
    assert out is None and peak < 100_000
    with pytest.raises(ValueError, match=rf"bomb.npz: its entries are \d+ bytes uncompressed, over the "
                                         rf"{2 * _MB + 1000}-byte limit of one file \(MAX_NPZ_BYTES\)"):
        load_npz(path)
    monkeypatch.setattr(npzfile, "MAX_ARRAY_BYTES", _MB)
    with pytest.raises(ValueError, match=rf"bomb.npz: key 'a' is {_MB + 128} bytes uncompressed, over the "
                                         rf"{_MB}-byte limit of one array \(MAX_ARRAY_BYTES\)"):
        load_npz(path)
    # An object array's 8-byte pointers count, though its pickle may carry each object in 2 bytes.
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, d=np.array([0] * 1000, dtype=object))
    assert pickled.stat().st_size < 3000 and load_npz(pickled, max_bytes=8000)["d"].tolist() == [0] * 1000
    with pytest.raises(ValueError, match=r"pickled.npz: key 'd': a pickled array of shape \(1000,\) object "
                                         r"\(8000 bytes\) is over the limit"):
        load_npz(pickled, max_bytes=5000)


# -- PNG dimensions: checked from the header before anything is decoded ---------------------------
def _png_with_header(width: int, height: int, body: bytes = b"") -> bytes:
    """A PNG signature, an IHDR chunk claiming ``width`` x ``height`` (8-bit RGB) and ``body``."""
    chunk = b"IHDR" + struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + chunk + struct.pack(">I", zlib.crc32(chunk)) + body


@pytest.fixture
def no_decoding(monkeypatch):
    def refuse(*args):
        raise AssertionError("cv2.imdecode ran on an image whose size had to be refused first")
    monkeypatch.setattr(cv2, "imdecode", refuse)


def test_huge_png_is_refused_before_decoding(tmp_path, no_decoding):
    """The issue's 30000 x 30000 PNG (875 KB, 5.9 GB decoded): refused from its 33-byte header."""
    path = tmp_path / "00004.png"
    path.write_bytes(_png_with_header(30000, 30000, b"\x00" * 1000))
    assert png_size(path) == (30000, 30000)
    with pytest.raises(ValueError, match=r"00004.png: image is 30000x30000, over MAX_IMAGE_PIXELS"):
        read_png(path, (30000, 30000))
    with pytest.raises(ValueError, match=r"00004.png: image is 30000x30000, the cameras are 64x48"):
        read_png(path, (64, 48))


@FUZZ
@given(width=st.one_of(st.integers(0, 80), st.integers(2**31 - 2, 2**32 - 1)),
       height=st.one_of(st.integers(0, 80), st.integers(2**31 - 2, 2**32 - 1)), how=byte_damage,
       damaged=st.booleans())
def test_png_header_sizes(work, width, height, how, damaged):
    """Any IHDR size over a valid 64 x 48 image, with or without byte damage: the image when its header
    says 64 x 48 and it decodes to that, else a ValueError naming the file."""
    image = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    png = cv2.imencode(".png", image)[1].tobytes()
    data = _png_with_header(width, height, png[33:]) if 0 < width < 2**31 and 0 < height < 2**31 \
        else png[:16] + struct.pack(">II", width, height) + png[24:]  # sizes struct.pack refuses, CRC left wrong
    path = work / "header.png"
    path.write_bytes(_damage(data, how) if damaged else data)
    out = _clean(lambda p: read_png(p, (64, 48), cv2.IMREAD_COLOR), path)
    if out is not None:
        assert out.shape == (48, 64, 3) and png_size(path) == (64, 48)
    if not damaged:
        assert (out is not None) == ((width, height) == (64, 48))
        if out is not None:
            assert np.array_equal(out, image)
