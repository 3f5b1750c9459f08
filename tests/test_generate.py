"""The simulated dataset: physically plausible, deterministic, consistent with its own images, readable."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import warpgs as wg
from warpgs.data import SceneDataset, load_npz
from warpgs.data.generate import generate_dataset


def _both_scenarios(root, **settings):
    """One test scene of each scenario under ``root`` (seed 3)."""
    for scenario in ("bowling", "cube_stacks"):
        generate_dataset(root, scenario, "test", scenes=1, seed=3, progress=False, **settings)
    return root


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory):
    return _both_scenarios(tmp_path_factory.mktemp("sim"), width=160, height=120, num_frames=12,
                           gaussians_per_object=500)


def _lowest_point(kind, extent, pose):
    """Lowest world z of an object at a pose [m]."""
    if kind == "cube":
        corners = (np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T * extent[0] / 2)
        return float((corners @ pose[:3, :3].T + pose[:3, 3])[:, 2].min())
    if kind == "ball":
        return float(pose[2, 3] - extent[0] / 2)
    r, hh = extent[0] / 2, extent[2] / 2 - extent[0] / 2
    ends = np.array([[0, 0, -hh], [0, 0, hh]]) @ pose[:3, :3].T + pose[:3, 3]
    return float(ends[:, 2].min() - r)


@pytest.mark.parametrize("scenario", ["bowling", "cube_stacks"])
def test_physics_is_plausible(sim_root, scenario):
    scene = SceneDataset(sim_root, scenario, "test").scenes[0]
    gt = scene.ground_truth()
    poses, kinds, extents = gt["poses"], gt["kinds"], gt["extents"]
    assert np.isfinite(poses).all() and np.abs(poses[:, :, :3, 3]).max() < 2.0  # nothing explodes
    lowest = min(_lowest_point(k, e, p) for f in range(len(poses)) for k, e, p in zip(kinds, extents, poses[f]))
    assert lowest >= -0.005, f"an object sinks {-lowest * 1000:.1f} mm into the table"
    moved = np.linalg.norm(poses[-1, :, :3, 3] - poses[0, :, :3, 3], axis=1)
    assert moved.max() > 0.05  # the push / throw really moves things
    if scenario == "bowling":
        tilt = np.degrees(np.arccos(np.clip(poses[-1, 1:, 2, 2], -1, 1)))
        assert (tilt > 45).any(), "no pin toppled"
    else:
        drop = poses[0, :, 2, 3] - poses[-1, :, 2, 3]
        assert (drop > extents[:, 0] / 2).sum() >= len(drop) // 2, "the tower did not collapse"


def test_generation_is_deterministic(sim_root, tmp_path):
    generate_dataset(tmp_path, "bowling", "test", scenes=1, seed=3, width=160, height=120, num_frames=12,
                     gaussians_per_object=500, progress=False)
    a = SceneDataset(sim_root, "bowling", "test").scenes[0].ground_truth()["poses"]
    b = SceneDataset(tmp_path, "bowling", "test").scenes[0].ground_truth()["poses"]
    assert np.array_equal(a, b)


@pytest.mark.parametrize("scenario", ["bowling", "cube_stacks"])
def test_images_masks_depth_and_gaussians_agree(sim_root, scenario):
    ds = SceneDataset(sim_root, scenario, "test")
    scene = ds.scenes[0]
    assert len(ds) == 12 - 3 + 1 and scene.num_frames == 15
    s = ds[2]
    labels, images = s.labels[0], s.images[0]
    assert bool((images[labels == 0] == 0).all())  # rgb is foreground-masked
    g = s.gaussians.replace(means=s.positions[3], quats=s.quats[3])
    out = wg.render(g, s.cameras)
    inside = labels > 0
    assert out.alpha[inside].mean() > 0.85 and out.alpha[~inside].mean() < 0.05
    # Depth matches the geometry: the frame's own Gaussians (sampled on the true surfaces) render to it.
    frame = s.start + 3
    own = wg.render(wg.Gaussians.load(scene.gs_folder(frame) / "params_coarse.npz"), s.cameras)
    depth = scene.depth(frame)
    same = lambda a, b: a == b  # noqa: E731
    lab = scene.labels(frame)
    # Interior pixels (all 4 neighbours of the same object): a boundary pixel mixes surfaces.
    interior = (lab > 0) & same(lab, lab.roll(1, 1)) & same(lab, lab.roll(-1, 1)) & same(lab, lab.roll(1, 2)) \
        & same(lab, lab.roll(-1, 2))
    both = interior & (own.alpha > 0.5)
    assert both.sum() > 20
    assert (depth[both] - own.depth[both]).abs().median() < 0.01  # [m]
    # Pseudo-label poses are noisy estimates of the truth (a few mm), not the truth itself.
    err = np.linalg.norm(scene.poses[:, :, :3, 3] - scene.ground_truth()["poses"][:, :, :3, 3], axis=-1)
    assert 0 < err.mean() < 0.01
    assert s.gaussians.object_ids.dtype == torch.int64


def test_free_fall_matches_g_and_scenes_come_to_rest():
    from warpgs.data.simulate import SimObject, SimScene, sample_scene, simulate
    from warpgs.utils.conventions import FPS, GRAVITY

    drop = SimScene("cube_stacks", 0, [SimObject("cube", (0.06,), 0.1, 0.5, (0.5, 0.5, 0.5), (0.0, 0.0, 0.6))], 0.5)
    z = np.array([state.body_q.numpy()[0, 2] for _, _, state in simulate(drop, 10)])
    t = np.arange(len(z)) / FPS
    airborne = z > 0.03 + 0.005  # the cube's half edge above the table
    a2, _, _ = np.polyfit(t[airborne], z[airborne], 2)
    assert -2 * a2 == pytest.approx(GRAVITY, rel=0.01), f"free fall at {-2 * a2:.3f} m/s^2"
    for scenario in ("bowling", "cube_stacks"):
        scene = sample_scene(scenario, 4)
        masses = np.array([o.mass for o in scene.objects])
        start = np.linalg.norm(np.array([o.velocity for o in scene.objects]), axis=1)
        for frame, _, state in simulate(scene, 5 * FPS):  # 5 s
            pass
        speed = np.linalg.norm(state.body_qd.numpy()[:, :3], axis=1)
        # At rest: almost no kinetic energy left (a pin lying on its side may roll on: XPBD has no rolling friction).
        assert (masses * speed ** 2).sum() < 0.01 * (masses * start ** 2).sum(), f"{scenario}: still moving {speed}"
        assert (speed < 0.01).mean() >= 0.8, f"{scenario}: objects not at rest {speed}"


def test_pins_and_cubes_topple_in_most_scenes():
    from warpgs.data.simulate import sample_scene, simulate

    toppled = {"bowling": 0, "cube_stacks": 0}
    seeds = range(10, 16)
    for scenario in toppled:
        for seed in seeds:
            scene = sample_scene(scenario, seed)
            first = None
            for frame, _, state in simulate(scene, 25):
                first = state.body_q.numpy().copy() if first is None else first
            last = state.body_q.numpy()
            if scenario == "bowling":
                up = np.array([2 * (q[0] * q[2] + q[3] * q[1]) for q in last[1:, 3:]]), \
                    np.array([1 - 2 * (q[0] ** 2 + q[1] ** 2) for q in last[1:, 3:]])
                toppled[scenario] += bool((up[1] < np.cos(np.radians(45))).any())  # a pin's axis tilted past 45 deg
            else:
                edges = np.array([o.size[0] for o in scene.objects])
                toppled[scenario] += bool(((first[:, 2] - last[:, 2]) > edges / 2).any())  # a cube fell
    assert all(n >= 0.6 * len(seeds) for n in toppled.values()), toppled


def _mesh_labels(scene, frame: int, supersample: int = 8) -> np.ndarray:
    """(C, H, W) object labels of the gt/ meshes at their gt poses, each pixel labelled by what covers its centre.

    Per object, its triangles are painted far to near with their depth (exact for the convex toy shapes);
    each pixel then takes the nearest object. Rendered at ``supersample`` x and sampled at pixel centres.
    """
    import cv2
    import trimesh

    gt = scene.ground_truth()
    cams, s = scene.cameras, supersample
    objects = []
    for m, path in enumerate(sorted((scene.path / "gt" / "meshes").glob("*.obj"))):
        mesh = trimesh.load(path, force="mesh", process=False)
        pose = gt["poses"][frame, m]
        objects.append((mesh.vertices @ pose[:3, :3].T + pose[:3, 3])[mesh.faces])
    K, w2c = cams.K.double().numpy(), cams.w2c.double().numpy()
    out = np.zeros((len(cams), cams.height, cams.width), np.int64)
    for c in range(len(cams)):
        depth = np.full((len(objects), cams.height * s, cams.width * s), np.inf, np.float32)
        for m, tris in enumerate(objects):
            xc = tris @ w2c[c, :3, :3].T + w2c[c, :3, 3]
            uv = xc[..., :2] / xc[..., 2:] * K[c, [0, 1], [0, 1]] + K[c, :2, 2]  # pixel centres at +0.5
            points = np.round((uv * s - 0.5) * 16).astype(np.int32)  # cv2: centres at integers, 4 fractional bits
            z = xc[..., 2].mean(1)
            for i in np.argsort(-z):
                cv2.fillPoly(depth[m], [points[i]], float(z[i]), shift=4)
        nearest = depth.argmin(0) + 1
        nearest[np.isinf(depth.min(0))] = 0
        out[c] = nearest[s // 2::s, s // 2::s]
    return out


def _object_edges(labels: np.ndarray) -> np.ndarray:
    """Pixels whose 3x3 neighbourhood holds two different objects: where one object occludes another, a
    sub-pixel difference in silhouette moves pixels from one to the other."""
    import cv2

    objects = np.where(labels > 0, labels, 0).astype(np.float32)
    high = cv2.dilate(objects, np.ones((3, 3), np.uint8))
    low = -cv2.dilate(-np.where(labels > 0, objects, np.inf).astype(np.float32), np.ones((3, 3), np.uint8))
    return (high > low) & np.isfinite(low)


def _mask_ious(scene, frames, min_pixels=30):
    """IoU of every seg mask of >= min_pixels with the projected mesh, over all views and ``frames``
    (pixels on an edge between two objects do not count)."""
    ious = []
    for frame in frames:
        seg, meshes = scene.labels(frame).numpy(), _mesh_labels(scene, frame)
        for c in range(len(scene.cameras)):
            keep = ~_object_edges(meshes[c])
            for m in range(1, scene.num_objects + 1):
                a, b = (seg[c] == m) & keep, (meshes[c] == m) & keep
                if a.sum() >= min_pixels:
                    ious.append((a & b).sum() / (a | b).sum())
    return np.array(ious)


@pytest.fixture(scope="module")
def hires_root(tmp_path_factory):
    """Short scenes at 320x240: at 160x120 a toy pin covers ~30 px, where one boundary pixel costs 3% IoU."""
    return _both_scenarios(tmp_path_factory.mktemp("hires"), width=320, height=240, num_frames=4,
                           gaussians_per_object=50)


@pytest.mark.parametrize("scenario", ["bowling", "cube_stacks"])
def test_projected_meshes_match_the_seg_masks(hires_root, scenario):
    scene = SceneDataset(hires_root, scenario, "test", future=1).scenes[0]
    ious = _mask_ious(scene, range(scene.num_frames), min_pixels=50)
    assert len(ious) >= 8 and ious.min() >= 0.9, ious


def test_fixture_meshes_match_its_masks(fixture_scene):
    """The independent fixture read with warpgs's camera and pose conventions: its meshes land on its masks."""
    from warpgs.data import Scene

    ious = _mask_ious(Scene(fixture_scene), [0, 11, 22])
    assert len(ious) >= 30 and ious.mean() >= 0.9 and ious.min() >= 0.8, ious


def test_release_layout_variant_loads_to_the_same_tensors(sim_root, tmp_path):
    """The generator's scene and the same scene as the paper releases it (no depth/ or gt/, single-channel label
    PNGs instead of colour-coded ones) give identical training samples."""
    import shutil

    import cv2

    src = sim_root / "bowling" / "test" / "scene_00000"
    dst = tmp_path / "bowling" / "test" / "scene_00000"
    shutil.copytree(src, dst)
    shutil.rmtree(dst / "depth")
    shutil.rmtree(dst / "gt")
    scene = SceneDataset(sim_root, "bowling", "test").scenes[0]
    for c, files in enumerate(scene.seg_files):
        for f, path in enumerate(files):
            target = dst / "seg" / scene.cameras.names[c] / path.name
            assert cv2.imwrite(str(target), scene.labels(f)[c].numpy().astype(np.uint8))
    a, b = SceneDataset(sim_root, "bowling", "test"), SceneDataset(tmp_path, "bowling", "test")
    assert len(a) == len(b)
    assert b.scenes[0].depth(0) is None and b.scenes[0].ground_truth() is None
    for i in (0, len(a) - 1):
        sa, sb = a[i], b[i]
        for field in ("positions", "quats", "images", "labels"):
            assert torch.equal(getattr(sa, field), getattr(sb, field)), field
        for field in ("means", "quats", "log_scales", "logit_opacities", "sh", "object_ids"):
            assert torch.equal(getattr(sa.gaussians, field), getattr(sb.gaussians, field)), field
        assert torch.equal(sa.cameras.K, sb.cameras.K) and torch.equal(sa.cameras.w2c, sb.cameras.w2c)


def test_benchmark_specs_are_the_papers_splits():
    from warpgs.data.generate import BENCHMARKS
    from warpgs.data.variation import VARIED, SceneVariation, variation_from_spec

    for name, (width, height) in {"paper": (640, 480), "paper-320": (320, 240), "paper-320-varied": (320, 240)}.items():
        spec = BENCHMARKS[name]
        assert spec["scenes"] == {"bowling": {"train": 262, "test": 30}, "cube_stacks": {"train": 190, "test": 20}}
        assert (spec["width"], spec["height"]) == (width, height) and spec["name"].startswith(name + "-v")
        assert len(wg.Cameras.from_rig(spec["rig"])) == 4 and not spec["clean"]  # the noise is on
    assert len({spec["name"] for spec in BENCHMARKS.values()}) == len(BENCHMARKS)
    # The paper's fixed scheme, and the default data's varied draws over a 33x range of Gaussian densities.
    assert variation_from_spec(BENCHMARKS["paper-320"]) == SceneVariation()
    varied = variation_from_spec(BENCHMARKS["paper-320-varied"])
    assert varied.gaussians_per_object == (60, 2000) and varied.scene_ranges == VARIED.scene_ranges


def _files(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_a_scene_process_that_dies_is_an_error_not_a_hang(tmp_path):
    # A script without the __main__ guard: each spawned process imports it, runs the build again and
    # dies on the held data root. A Pool replaced such processes and waited for ever.
    script = tmp_path / "unguarded.py"
    script.write_text("from warpgs.data.generate import generate_dataset\n"
                      f"generate_dataset({str(tmp_path / 'data')!r}, 'bowling', 'train', scenes=2, width=32, "
                      "height=24, num_frames=2, gaussians_per_object=20, workers=2, progress=False)\n")
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=600)
    assert done.returncode != 0
    assert "a scene process died" in done.stderr and "__main__" in done.stderr, done.stderr[-2000:]


def test_benchmark_workers_resume_and_spec_check(tmp_path):
    """Two worker processes write the same bytes as one; a rerun skips finished scenes; a folder of
    another spec is refused."""
    from warpgs.data import generate

    tiny = {"name": "tiny-v1", "seed": 7, "rig": "table4", "width": 32, "height": 24, "num_frames": 2,
            "gaussians_per_object": 20, "clean": False, "compress": True,
            "scenes": {"bowling": {"train": 1}, "cube_stacks": {"test": 1}}}
    settings = {key: tiny[key] for key in ("seed", "width", "height", "num_frames", "gaussians_per_object", "compress")}
    generate_dataset(tmp_path / "one", "bowling", "train", scenes=1, progress=False, **settings)
    generate_dataset(tmp_path / "one", "cube_stacks", "test", scenes=1, progress=False, **settings)
    scenes = generate.generate_benchmark(tmp_path / "two", tiny, workers=2, progress=False)
    one, two = _files(tmp_path / "one"), _files(tmp_path / "two")
    assert two.pop(Path("benchmark.json")) and len(one) > 50 and one == two
    # The deflated files load (Gaussians and the pickled Gamma / colour table).
    params = json.loads((scenes[0] / "gt" / "sim_params.json").read_text())
    gs = scenes[0] / "gs" / str(params["first_video_frame"])
    assert len(wg.Gaussians.load(gs / "params_coarse.npz")) == 20 * len(params["objects"])
    assert load_npz(gs / "gs_soft_ids_coarse.npz")["gaussian_ids_to_object_ids"].shape[1] == 4
    # Resume: finished scenes are kept as they are, a missing one is rebuilt the same.
    stamps = {p: p.stat().st_mtime_ns for p in scenes}
    shutil.rmtree(scenes[1])
    generate.generate_benchmark(tmp_path / "two", tiny, workers=2, progress=False)
    assert scenes[0].stat().st_mtime_ns == stamps[scenes[0]] and _files(tmp_path / "two") == {
        **two, Path("benchmark.json"): (tmp_path / "two" / "benchmark.json").read_bytes()}
    # One scenario at a time builds the same scenes as the whole benchmark at once.
    three = generate.generate_benchmark(tmp_path / "three", tiny, progress=False, scenarios=["cube_stacks"])
    assert three == [tmp_path / "three" / "cube_stacks" / "test" / scenes[1].name]
    assert _files(tmp_path / "three" / "cube_stacks") == _files(tmp_path / "two" / "cube_stacks")
    with pytest.raises(ValueError, match="scenarios: \\['pool'\\] not in 'tiny-v1'"):
        generate.generate_benchmark(tmp_path / "three", tiny, progress=False, scenarios=["pool"])
    with pytest.raises(ValueError, match="tiny-v1"):
        generate.generate_benchmark(tmp_path / "two", {**tiny, "name": "tiny-v2"}, progress=False)
    with pytest.raises(ValueError, match="without benchmark.json"):
        generate.generate_benchmark(tmp_path / "one", tiny, progress=False)  # generate_dataset's scenes


def test_a_build_says_where_its_time_went(tmp_path, capsys):
    """Each scene's phases are timed in its process and summed into one line after the bar."""
    from warpgs.data.generate import SCENE_PHASES, generate_scene

    seconds = {}
    generate_scene(tmp_path / "scene", "bowling", 5, wg.Cameras.from_rig("table4", width=32, height=24),
                   num_frames=2, gaussians_per_object=20, seconds=seconds)
    assert set(seconds) == set(SCENE_PHASES) and all(value > 0 for value in seconds.values())
    generate_dataset(tmp_path / "data", "bowling", "train", scenes=2, width=32, height=24, num_frames=2,
                     gaussians_per_object=20, workers=2)
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("bowling/train: 2 scenes in ") and "over 2 process(es)" in line
    shares = [int(part.rsplit(" ", 2)[-2]) for part in line.split(": ", 2)[-1].split(", ")]
    assert len(shares) == len(SCENE_PHASES) and 97 <= sum(shares) <= 103, line


_TINY = {"name": "tiny-v1", "seed": 7, "rig": "table4", "width": 32, "height": 24, "num_frames": 2,
         "gaussians_per_object": 20, "clean": False, "compress": False, "scenes": {"bowling": {"train": 1}}}


def test_gamma_on_the_simulations_device_kind_keeps_a_builds_record(tmp_path, monkeypatch):
    """A build's record names gamma_device only where it is another kind than device, so roots built before
    the option (or with it set to the same kind) are resumed, not refused; Gamma of another kind is."""
    from warpgs.data import generate

    seconds = {}
    generate.generate_benchmark(tmp_path, _TINY, progress=False, seconds=seconds)
    assert set(seconds) == set(generate.SCENE_PHASES) and seconds["gamma"] > 0
    record = (tmp_path / "benchmark.json").read_text()
    assert "gamma_device" not in json.loads(record)
    generate.generate_benchmark(tmp_path, _TINY, progress=False, gamma_device="cpu")
    assert (tmp_path / "benchmark.json").read_text() == record
    monkeypatch.setattr(generate, "_check_device", lambda device, name="device": None)  # no GPU asked for here
    with pytest.raises(ValueError, match="built on 'cpu', not 'tiny-v1' on 'cpu', Gamma on 'cuda'"):
        generate.generate_benchmark(tmp_path, _TINY, progress=False, gamma_device="cuda")


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_gamma_on_the_gpu_beside_a_cpu_simulation(tmp_path):
    """device='cpu' with gamma_device='cuda': the CPU scene's simulation, images and Gaussians, and its
    Gamma up to the rasterisers' float32 rounding; the record names both kinds."""
    from warpgs.data import generate

    cpu = generate.generate_benchmark(tmp_path / "cpu", _TINY, progress=False)[0]
    split = generate.generate_benchmark(tmp_path / "split", _TINY, progress=False, gamma_device="cuda")[0]
    assert json.loads((tmp_path / "split" / "benchmark.json").read_text())["gamma_device"] == "cuda"
    a, b = _files(cpu), _files(split)
    gamma_files = sorted(p for p in a if p.name == "gs_soft_ids_coarse.npz")
    assert set(a) == set(b) and len(gamma_files) == _TINY["num_frames"]
    assert all(a[p] == b[p] for p in a if p not in gamma_files)
    for p in gamma_files:
        ga, gb = (load_npz(root / p)["gaussian_ids_to_object_ids"] for root in (cpu, split))
        assert ga.shape == gb.shape and ga.max() > 0.1
        np.testing.assert_allclose(gb, ga, atol=1e-4)


def test_generator_arguments_are_checked(tmp_path):
    from warpgs.data import generate

    with pytest.raises(ValueError, match="workers"):
        generate_dataset(tmp_path, "bowling", "train", scenes=1, workers=0)
    with pytest.raises(ValueError, match="device"):
        generate_dataset(tmp_path, "bowling", "train", scenes=1, device="gpu")
    with pytest.raises(ValueError, match="gamma_device: expected 'cpu', 'cuda' or 'cuda:N', got 'gpu'"):
        generate_dataset(tmp_path, "bowling", "train", scenes=1, gamma_device="gpu")
    with pytest.raises(ValueError, match="gamma_device: expected"):
        generate.generate_benchmark(tmp_path, "paper", gamma_device="gpu")
    with pytest.raises(ValueError, match="benchmark"):
        generate.generate_benchmark(tmp_path, "paper-1080")
    with pytest.raises(SystemExit):
        generate.main(["--benchmark", "paper", "--out", str(tmp_path), "--width", "320"])
    assert not any(tmp_path.iterdir())
