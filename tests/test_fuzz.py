"""Every reader fuzzed: damaged or hostile files give a ValueError naming the file, never another crash.

Each property is: reading the mutated file either succeeds with valid data (the mutation was
harmless) or raises ValueError whose message names the file. Any other exception, a hang or a
huge allocation fails the test (absurd counts must be refused before anything is allocated).
"""

import json
import os
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from conftest import FIXTURE_SCENE, random_gaussians
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import warpgs as wg
from warpgs.data import Scene, load_npz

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
    src = FIXTURE_SCENE / "gs" / "0" / "params_coarse.npz"
    path = work / "params_coarse.npz"
    path.write_bytes(_damage(src.read_bytes(), how))
    _clean(wg.Gaussians.load, path)
    ids = work / "gs_soft_ids_coarse.npz"
    ids.write_bytes(_damage((FIXTURE_SCENE / "gs" / "0" / "gs_soft_ids_coarse.npz").read_bytes(), how))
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


image_damage = st.sampled_from(["wider", "taller", "gray", "rgba", "uint16", "uint8", "truncated", "not_png", "labels_big"])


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
        victim = dst / "gs" / str(min(frame, len(scene.gs_frames) - 1))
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
