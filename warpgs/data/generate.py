"""Simulated multi-view collision dataset in the paper's scene layout.

    python -m warpgs.data.generate --scenario bowling --scenes 4 --out data/sim --split train
    python -m warpgs.data.generate --benchmark paper --out data/paper --workers 16 --device cuda

``--benchmark`` builds a named spec of ``BENCHMARKS`` (the paper's splits of both scenarios, at
640x480 or, ``paper-320``, 320x240; ``paper-320-varied`` draws them from the default data's varied
distribution) over processes, with one progress bar over all scenes.

Per scene: newton (SolverXPBD) simulates the objects, newton's SensorCamera
renders RGB, depth and per-shape masks in the calibrated rig, and the scene is
written through ``warpgs.data.layout`` (the released layout plus ``depth/`` and
``gt/``). The data carries the paper's noise (docs/architecture.md): every gs/ frame
is an independent surface sample, obj_poses/ are per-camera estimates with
mm / degree errors, and Gamma scores come from rendering contributions to the
masks. ``--clean`` turns the pose noise off. Each scene is written to a
temporary folder and renamed when complete, so an interrupted run resumes by
skipping finished scenes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import shutil
import time
import zipfile
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import cv2
import numpy as np
import torch
import warp as wp
from tqdm import tqdm

from ..core.cameras import Cameras
from ..core.gaussians import Gaussians
from ..core.raster import rendering_contributions
from ..model.rotations import matrix_to_quat
from ..utils.atomic import atomic_write
from ..utils.bridge import wxyz_to_xyzw
from ..utils.checks import check_int
from ..utils.cli import add_debug_flag, one_line_errors
from ..utils.conventions import FPS, SH_C0
from ..utils.locks import LOCK_NAME, hold_folder
from .layout import EXTRA_IMAGE_FRAMES, SEG_PALETTE, SceneFiles
from .scene import RELEASE_EXCLUDED_SCENES
from .simulate import SUBSTEPS, SimScene, body_poses, sample_scene, simulate
from .variation import VARIED, SceneVariation, scene_rig, variation_from_spec

__all__ = ["generate_scene", "generate_dataset", "generate_benchmark", "BENCHMARKS", "object_mesh", "surface_gaussians",
           "first_video_frame", "scene_numbers"]

MIN_MASK_FRACTION = 30 / (640 * 480)  # a pose is estimated only where the mask has >= 30 px at 640x480
FIRST_FRAME_RANGE = (10, 61)  # a scene's first video frame is drawn from [10, 61), as the release's start mid-video
# A point counts as seen where it lies at most this far behind a depth image's surface: 2 mm plus one
# pixel's footprint at its depth (a pixel's one depth stands for a slanted patch of surface).
VISIBLE_DEPTH_TOLERANCE = 0.002  # [m]
VISIBLE_DEPTH_PIXELS = 1.0
MIN_UNSEEN_KEPT = 8  # Gaussians an object seen by no camera keeps (its least hidden surface points)
# generate_scene's phases: newton's simulation and rendering (with the image files), surface sampling (and
# the visibility test), Gamma, the pose estimates, and writing the rest (gs/, gt/, deflating, the rename).
SCENE_PHASES = ("simulate_render", "gaussians", "gamma", "poses", "write")


def scene_numbers(scenario: str, count: int) -> list[int]:
    """The first ``count`` scene numbers not excluded for ``scenario``."""
    excluded = RELEASE_EXCLUDED_SCENES.get(scenario, frozenset())
    numbers, n = [], 0
    while len(numbers) < count:
        if n not in excluded:
            numbers.append(n)
        n += 1
    return numbers


def object_mesh(o):
    import trimesh

    if o.kind == "ball":
        return trimesh.creation.icosphere(subdivisions=3, radius=o.size[0])
    if o.kind == "pin":
        return trimesh.creation.capsule(height=2 * o.size[1], radius=o.size[0], count=[16, 16])
    return trimesh.creation.box(extents=[o.size[0]] * 3)


def surface_gaussians(meshes, colours, poses, per_object: int, rng, seen=None) -> Gaussians:
    """An independent surface sample (as a per-frame GS fit gives): flat Gaussians along the surface.

    ``seen``: None, or a function of world points (P, 3) -> (P,) how far [m] each lies behind the
    nearest camera's depth image (<= 0: some camera sees it). Then only seen points are kept (drawn
    from 4 times the candidates, at most ``per_object`` an object; an object seen nowhere keeps its
    ``MIN_UNSEEN_KEPT`` least hidden points), as a GS fit has no Gaussians on hidden faces.
    """
    import trimesh

    means, quats, scales, sh, ids = [], [], [], [], []
    for m, (mesh, colour, pose) in enumerate(zip(meshes, colours, poses)):
        draws = per_object if seen is None else 4 * per_object
        pts, faces = trimesh.sample.sample_surface(mesh, draws, seed=int(rng.integers(2**31)))
        normals = mesh.face_normals[faces]
        world = pts @ pose[:3, :3].T + pose[:3, 3]
        n_world = normals @ pose[:3, :3].T
        if seen is not None:
            hidden = seen(world)
            keep = np.flatnonzero(hidden <= 0)[:per_object]
            if len(keep) < MIN_UNSEEN_KEPT:
                keep = np.argsort(hidden, kind="stable")[:MIN_UNSEEN_KEPT]
            world, n_world = world[keep], n_world[keep]
        count = len(world)
        # Rotation taking local z to the normal (Gaussian flat in its local xy plane).
        z = np.array([0.0, 0.0, 1.0])
        axis = np.cross(z, n_world)
        s = np.linalg.norm(axis, axis=1, keepdims=True)
        c = n_world @ z
        angle = np.arctan2(s[:, 0], c)
        axis = np.where(s > 1e-9, axis / np.maximum(s, 1e-12), np.array([1.0, 0.0, 0.0]))
        q = np.concatenate([np.cos(angle / 2)[:, None], axis * np.sin(angle / 2)[:, None]], 1)
        spacing = np.sqrt(mesh.area / per_object)  # the density of the whole surface's sample
        means.append(world)
        quats.append(q)
        scales.append(np.log(np.tile([0.6 * spacing, 0.6 * spacing, 0.15 * spacing], (count, 1))))
        dc = (np.asarray(colour) - 0.5) / SH_C0
        coeffs = np.zeros((count, 16, 3))
        coeffs[:, 0] = dc
        sh.append(coeffs)
        ids.append(np.full(count, m))
    f32 = lambda a: torch.from_numpy(np.concatenate(a).astype(np.float32))  # noqa: E731
    n = sum(len(a) for a in means)
    return Gaussians(f32(means), f32(quats), f32(scales), torch.full((n,), 3.0), f32(sh),
                     object_ids=torch.from_numpy(np.concatenate(ids)).long())


def depth_visibility(cams: Cameras, depth: np.ndarray):
    """``seen`` for :func:`surface_gaussians`: how far [m] points lie behind the surface of the depth
    images ``depth`` (C, H, W; 0 = background) of ``cams``, the least over the cameras that hold them in
    view, less the tolerance (``VISIBLE_DEPTH_TOLERANCE`` + ``VISIBLE_DEPTH_PIXELS`` footprints);
    points no camera holds in view get +inf."""
    cams = cams.to(dtype=torch.float64)
    fx = cams.K[:, 0, 0].numpy()

    def seen(points: np.ndarray) -> np.ndarray:
        uv, z = (t.numpy() for t in cams.project(torch.from_numpy(points)))  # (C, P, 2), (C, P); NaN behind
        best = np.full(len(points), np.inf)
        for v in range(len(cams)):
            front = z[v] > 0
            col = np.floor(np.where(front, uv[v, :, 0], -1)).astype(np.int64)
            row = np.floor(np.where(front, uv[v, :, 1], -1)).astype(np.int64)
            inside = front & (col >= 0) & (col < cams.width) & (row >= 0) & (row < cams.height)
            surface = np.zeros(len(points))
            surface[inside] = depth[v, row[inside], col[inside]]
            inside &= (surface > 0) & np.isfinite(surface)
            tolerance = VISIBLE_DEPTH_TOLERANCE + VISIBLE_DEPTH_PIXELS * z[v] / fx[v]
            best = np.minimum(best, np.where(inside, z[v] - surface - tolerance, np.inf))
        return best

    return seen


def _camera_transforms(cams: Cameras, device: str) -> wp.array:
    """OpenCV world-to-camera -> newton camera-to-world transforms (camera looks along -Z, +Y up)."""
    c2w = cams.c2w.double()
    R = c2w[:, :3, :3] @ torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
    q = wxyz_to_xyzw(matrix_to_quat(R)).float().numpy()
    p = c2w[:, :3, 3].float().numpy()
    return wp.array([wp.transform(wp.vec3(*pi), wp.quat(*qi)) for pi, qi in zip(p, q)], dtype=wp.transformf,
                    device=device)


def _noisy_pose(pose: np.ndarray, sigma_t: float, sigma_r_deg: float, rng) -> np.ndarray:
    axis_angle = rng.normal(0, np.radians(sigma_r_deg), 3)
    R_noise, _ = cv2.Rodrigues(axis_angle)
    out = pose.copy()
    out[:3, :3] = R_noise @ pose[:3, :3]
    out[:3, 3] += rng.normal(0, sigma_t, 3)
    return out


def _deflate_npz(path: Path) -> None:
    """Rewrite an .npz with its entries deflated (zlib level 1: nearly as small as level 6, twice as fast)."""
    packed = path.with_name(path.name + ".deflating")
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(packed, "w") as dst:
        for info in src.infolist():
            dst.writestr(zipfile.ZipInfo(info.filename, info.date_time), src.read(info),
                         compress_type=zipfile.ZIP_DEFLATED, compresslevel=1)
    os.replace(packed, path)


def _check_device(device: str, name: str = "device") -> None:
    if not isinstance(device, str) or not (device == "cpu" or device == "cuda" or device.startswith("cuda:")):
        raise ValueError(f"{name}: expected 'cpu', 'cuda' or 'cuda:N', got {device!r}")
    if device != "cpu" and not wp.is_cuda_available():
        raise ValueError(f"{name}: {device!r} requested, but Warp finds no CUDA device here")
    index = device.partition(":")[2]
    if index and not (index.isdigit() and int(index) < wp.get_cuda_device_count()):
        raise ValueError(f"{name}: {device!r} requested, but Warp finds {wp.get_cuda_device_count()} CUDA device(s)")


def _check_devices(device: str, gamma_device: str | None) -> None:
    """``device``, and ``gamma_device`` where one is given (None: Gamma on ``device``)."""
    _check_device(device)
    if gamma_device is not None:
        _check_device(gamma_device, "gamma_device")


def first_video_frame(seed: int) -> int:
    """The video frame index a simulated scene starts at (files are numbered from it, as in the release)."""
    return int(np.random.default_rng([seed, 35]).integers(*FIRST_FRAME_RANGE))


def generate_scene(out_dir: Path, scenario: str, seed: int, cams: Cameras, num_frames: int = 20,
                   gaussians_per_object: int = 400, clean: bool = False, device: str = "cpu",
                   compress: bool = False, variation: SceneVariation | None = None,
                   seconds: dict | None = None, gamma_device: str | None = None) -> dict:
    """Simulate, render and write one scene folder (``num_frames`` gs/ frames, 3 more rgb frames),
    its files numbered by video frame from ``first_video_frame(seed)``.

    ``variation``: the scene's ranges, simulator, Gaussian count, noise level and visibility rule
    (:class:`~warpgs.data.variation.SceneVariation`; None: the fixed scheme). Its per-scene draws come
    from their own generator, so the fixed scheme's scenes stay as they were.

    ``device``: where newton simulates and renders and Gamma is computed ("cpu", "cuda", "cuda:N").
    CPU scenes repeat byte for byte, CUDA scenes are meant to match on every GPU; the two differ in
    rounding, which the collisions amplify. ``gamma_device``: where Gamma alone is computed (None:
    ``device``). Many processes sharing one GPU each launch newton's many small kernels into their own
    context; simulating on their CPU cores and computing only Gamma (70 % of a CPU scene) on the GPU is
    the other way to split a build (``benchmarks/generate.py`` times both). Gamma's rounding differs
    between devices as the simulation's does, so a scene depends on both. ``compress``: deflate the
    .npz files (about 14x smaller: the unused SH bands and most of Gamma are zeros).

    ``seconds``: a dict that gets the wall seconds of each phase added to it (``SCENE_PHASES``), to see
    where a build's time goes.
    """
    from newton.sensors import SensorCamera

    _check_devices(device, gamma_device)
    gamma_device = device if gamma_device is None else gamma_device
    variation = SceneVariation() if variation is None else variation
    scene: SimScene = sample_scene(scenario, seed, variation.scene_ranges)
    rng = np.random.default_rng(seed + 1)
    draws = np.random.default_rng([seed, 23])
    if variation.gaussians_per_object is not None:
        low, high = variation.gaussians_per_object
        gaussians_per_object = int(draws.integers(low, high + 1))
    noise_level = float(draws.uniform(*variation.pose_noise))  # exactly 1.0 for the fixed scheme's (1, 1)
    visible_only = variation.scene_visible_only(seed)
    first = first_video_frame(seed)
    m = len(scene.objects)
    w, h, c = cams.width, cams.height, len(cams)
    total = num_frames + EXTRA_IMAGE_FRAMES
    meshes = [object_mesh(o) for o in scene.objects]
    tmp = out_dir.with_name(out_dir.name + f".tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    seconds = {} if seconds is None else seconds
    clock = [time.perf_counter()]

    def phase_done(name: str) -> None:
        now = time.perf_counter()
        seconds[name] = seconds.get(name, 0.0) + now - clock[0]
        clock[0] = now

    try:  # a failed or interrupted scene leaves no temp folder behind
        files = SceneFiles(tmp)
        poses = np.zeros((total, m, 4, 4))
        velocities = np.zeros((total, m, 3))
        labels_all = np.zeros((total, c, h, w), dtype=np.int64)
        depth_all = np.zeros((total, c, h, w), dtype=np.float32)
        fy = float(cams.K[0, 1, 1])
        rays = SensorCamera.compute_camera_rays_pinhole(w, h, camera_fov=2 * np.arctan(h / 2 / fy), device=device)
        transforms = _camera_transforms(cams, device)
        sensor = None
        for frame, model, state in simulate(scene, total, device, variation.simulator):
            if sensor is None:
                sensor = SensorCamera(model)
                sensor.create_default_light()
                color = sensor.allocate_image_color(c, w, h)
                depth = sensor.allocate_image_depth(c, w, h)
                index = sensor.allocate_image_shape_index(c, w, h)
                world = wp.zeros(c, dtype=wp.int32, device=device)  # every view sees the one simulated world
            poses[frame] = body_poses(state.body_q.numpy())
            velocities[frame] = state.body_qd.numpy()[:, :3]
            model.bvh_refit_shapes(state)
            sensor.update(state, transforms, rays, color_image=color, forward_depth_image=depth,
                          shape_index_image=index, world_indices=world)
            shape = index.numpy().astype(np.int64)
            label = np.where((shape >= 1) & (shape <= m), shape, 0)  # shape 0 is the table
            labels_all[frame] = label
            rgb = color.numpy().view(np.uint8).reshape(c, h, w, 4)[..., :3] * (label > 0)[..., None]
            if frame == 0:
                # Gaussian colours as a GS fit would see them: each object's mean shaded colour in the masks.
                seen = [rgb[label == i + 1] for i in range(m)]
                observed = [px.mean(0) / 255.0 if len(px) else np.asarray(o.colour)
                            for px, o in zip(seen, scene.objects)]
            depth_m = depth.numpy()
            depth_all[frame] = depth_m
            for v, name in enumerate(cams.names):
                files.write_images(name, first + frame, rgb[v], label[v], depth_m[v])
        files.write_cameras(cams)
        phase_done("simulate_render")
        # Per-frame independent Gaussians, with Gamma from their rendering contributions to the masks.
        cams_on_device = cams.to(gamma_device)
        for frame in range(num_frames):
            seen = depth_visibility(cams, depth_all[frame]) if visible_only else None
            g = surface_gaussians(meshes, observed, poses[frame], gaussians_per_object, rng, seen)
            phase_done("gaussians")
            labels = torch.from_numpy(labels_all[frame]).to(gamma_device)
            gamma = rendering_contributions(g.to(gamma_device), cams_on_device, labels, m).cpu()
            phase_done("gamma")
            files.write_gaussians(first + frame, g, gamma.numpy(), cams.names)
            phase_done("write")
        # Per-camera pose estimates: a few mm and a degree or two of error, differing per camera.
        noise = {}
        for v, name in enumerate(cams.names):
            sigma_t, sigma_r = (0.0, 0.0) if clean else (noise_level * rng.uniform(0.001, 0.005),
                                                         noise_level * rng.uniform(0.5, 2.0))
            noise[name] = {"sigma_t_m": sigma_t, "sigma_r_deg": sigma_r}
            table, errors = {}, {}
            for i in range(m):
                table[i], errors[i] = {}, {}
                for f in range(total):
                    if (labels_all[f, v] == i + 1).mean() >= MIN_MASK_FRACTION:
                        noisy = _noisy_pose(poses[f, i], sigma_t, sigma_r, rng)
                        table[i][first + f] = noisy
                        errors[i][first + f] = float(np.linalg.norm(noisy[:3, 3] - poses[f, i, :3, 3]))
            files.write_object_poses(name, table, errors)
        phase_done("poses")
        # Ground truth, read only by evaluation.
        objects = scene.objects
        arrays = dict(poses=poses, velocities=velocities, kinds=np.array([o.kind for o in objects]),
                      extents=np.array([o.extents for o in objects]), masses=np.array([o.mass for o in objects]),
                      frictions=np.array([o.friction for o in objects]), seg_colors=SEG_PALETTE[:m],
                      times=np.arange(total) / FPS)
        simulator = {"xpbd": "newton SolverXPBD",
                     "mujoco": "newton SolverMuJoCo (MuJoCo C engine)"}[variation.simulator]
        params = {"scenario": scenario, "seed": seed, "first_video_frame": first, "simulator": simulator,
                  "fps": FPS, "substeps_per_frame": SUBSTEPS[variation.simulator],
                  "angular_damping": scene.angular_damping,
                  "gaussians_per_object": gaussians_per_object, "visible_only": visible_only,
                  "cameras": len(cams), "n_frames_gs": num_frames, "n_frames_rgb": total,
                  "table_friction": scene.table_friction, "obj_pose_noise": noise, "clean": clean,
                  "objects": [{"kind": o.kind, "size": list(o.size), "mass": o.mass, "friction": o.friction,
                               "colour": list(o.colour), "velocity": list(o.velocity), "spin": list(o.spin)}
                              for o in scene.objects],
                  "conventions": {"pose": "4x4 world-from-object", "depth_png": "uint16 z-depth in mm, 0 = background",
                                  "frames": "files are numbered by video frame from first_video_frame (the push); "
                                            "gt/ rows are offsets 0.. from it; gs/ has 3 frames fewer than rgb/"}}
        files.write_ground_truth(arrays, meshes, params)
        if compress:
            for path in sorted(tmp.rglob("*.npz")):
                _deflate_npz(path)
        shutil.rmtree(out_dir, ignore_errors=True)
        os.replace(tmp, out_dir)
        phase_done("write")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return params


# The named benchmarks, each a version: bump it whenever its spec or the generator's output changes (an
# output folder holds one version, see generate_benchmark). Scene counts are the paper's splits.
# 2000 Gaussians an object: a 640x480 pixel covers ~2.5 mm of the table, and 2000 samples space ~2 mm
# on a pin and ~4.6 mm on a mean cube (about one a pixel), 12k-16k a scene (the paper's fits: tens of
# thousands); on CPU, Gamma's time grows with them (README, "Simulated benchmark").
_PAPER_SCENES = {"bowling": {"train": 262, "test": 30}, "cube_stacks": {"train": 190, "test": 20}}
_PAPER_SETTINGS = {"seed": 0, "rig": "table4", "num_frames": 20, "gaussians_per_object": 2000, "clean": False,
                   "compress": True, "scenes": _PAPER_SCENES}
BENCHMARKS = {
    "paper": {"name": "paper-v1", "width": 640, "height": 480, **_PAPER_SETTINGS},
    "paper-320": {"name": "paper-320-v1", "width": 320, "height": 240, **_PAPER_SETTINGS},  # fast experiments
    # The same splits drawn from the default data's varied distribution, with 60-2000 Gaussians an object:
    # a paper-preset model trained on paper-320's fixed 2000 diverges on scenes of 100 an object
    # (docs/results.md, "GPU-trained models").
    "paper-320-varied": {"name": "paper-320-varied-v1", "width": 320, "height": 240, **_PAPER_SETTINGS,
                         "variation": dataclasses.replace(VARIED, gaussians_per_object=(60, 2000)).to_dict()},
}
_SCENE_SETTINGS = ("rig", "width", "height", "num_frames", "gaussians_per_object", "clean", "compress")


def _scene_jobs(root: Path, scenario: str, split: str, scenes: int, seed: int) -> list[tuple[Path, str, int]]:
    """(folder, scenario, scene seed) of the first ``scenes`` scenes of a split."""
    split_offset = {"train": 0, "test": 1_000_000}.get(split, 2_000_000)
    return [(Path(root) / scenario / split / f"scene_{number:05d}", scenario, seed * 10_000_000 + split_offset + i)
            for i, number in enumerate(scene_numbers(scenario, scenes))]


def _is_finished(scene: Path) -> bool:
    return SceneFiles(scene).sim_params.exists()  # written last, before the rename


def _generate_job(job: tuple[Path, str, int], settings: dict) -> dict:
    """Write one scene; returns its phase seconds."""
    path, scenario, seed = job
    variation = variation_from_spec(settings)
    cams = scene_rig(settings["rig"], settings["width"], settings["height"], variation.rig_jitter, seed)
    seconds = {}
    generate_scene(path, scenario, seed, cams, settings["num_frames"], settings["gaussians_per_object"],
                   settings["clean"], settings["device"], settings["compress"], variation, seconds,
                   settings["gamma_device"])
    return seconds


def _built_on(record: dict) -> str:
    """A benchmark record's device kinds, as a refusal names them."""
    gamma = f", Gamma on {record['gamma_device']!r}" if "gamma_device" in record else ""
    return f"{record.get('device')!r}{gamma}"


def _phase_summary(totals: dict, scenes: int, wall: float, processes: int) -> str:
    """One line: the build's wall time and each phase's share of the processes' summed time."""
    busy = sum(totals.values()) or 1.0
    shares = ", ".join(f"{name} {100 * totals.get(name, 0.0) / busy:.0f} %" for name in SCENE_PHASES)
    return (f"{scenes} scenes in {wall:.0f} s over {processes} process(es), {busy / scenes:.1f} s a scene in a "
            f"process: {shares}")


def _one_thread() -> tuple[int, int]:
    """Let torch and OpenCV use one thread; returns their previous thread counts.

    A scene's torch work is many small ops (validation, copies), which threads only slow down, twice
    over on busy cores (2.2x a scene on 2 shared cores); Warp's CPU kernels run on one thread anyway.
    """
    previous = torch.get_num_threads(), cv2.getNumThreads()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    return previous


def _remove_temp_folders(split_folders: set[Path]) -> None:
    """Remove the ``scene_*.tmp-<pid>`` folders of builds that died (SIGKILL, power): the caller holds the
    root's lock, so no live build owns one (a killed build's pool workers may still finish a scene: it is
    built again, alike, since a scene depends on its seed alone)."""
    for folder in split_folders:
        for tmp in folder.glob("scene_*.tmp-*") if folder.is_dir() else ():
            shutil.rmtree(tmp, ignore_errors=True)


def _run_jobs(jobs: list, settings: dict, workers: int, progress: bool, desc: str, seconds: dict | None = None) -> None:
    """Generate the unfinished scenes of ``jobs``, over ``workers`` processes, with one progress bar;
    ``seconds`` gets the scenes' phase seconds added (``SCENE_PHASES``)."""
    workers = check_int("workers", workers)
    _check_devices(settings["device"], settings["gamma_device"])
    _remove_temp_folders({job[0].parent for job in jobs})
    pending = [job for job in jobs if not _is_finished(job[0])]
    processes = min(workers, len(pending))
    totals, start = {}, time.perf_counter()

    def add(seconds: dict) -> None:
        for name, value in seconds.items():
            totals[name] = totals.get(name, 0.0) + value
        bar.update()

    with tqdm(total=len(jobs), initial=len(jobs) - len(pending), desc=desc, unit="scene",
              disable=not progress) as bar:
        if processes <= 1:
            torch_threads, cv2_threads = _one_thread()
            try:
                for job in pending:
                    add(_generate_job(job, settings))
            finally:
                torch.set_num_threads(torch_threads)
                cv2.setNumThreads(cv2_threads)
        else:
            _run_in_processes(pending, settings, processes, desc, add)
    if progress and pending:
        print(f"{desc}: {_phase_summary(totals, len(pending), time.perf_counter() - start, max(processes, 1))}")
    if seconds is not None:
        for name, value in totals.items():
            seconds[name] = seconds.get(name, 0.0) + value


def _run_in_processes(pending: list, settings: dict, processes: int, desc: str, add) -> None:
    """Generate ``pending`` over ``processes`` spawned processes, handing each scene's seconds to ``add``."""
    # spawn, not fork: a forked child would share the parent's Warp / CUDA state. On CUDA the
    # processes share the GPU, each with its own context. An executor, not a Pool: a Pool replaces
    # a worker that dies and waits for its scene for ever.
    with ProcessPoolExecutor(processes, mp_context=mp.get_context("spawn"), initializer=_one_thread) as pool:
        try:
            for done in as_completed([pool.submit(_generate_job, job, settings) for job in pending]):
                add(done.result())
        except BrokenProcessPool as e:
            raise RuntimeError(f"{desc}: a scene process died (killed, out of memory, or crashed in native "
                               f"code; in a script, call the generator under if __name__ == '__main__': the "
                               f"processes are spawned and import it); the finished scenes are kept and a "
                               f"rerun goes on from them") from e
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)  # a scene failed: drop those not yet handed to a process
            raise


def generate_dataset(root: Path, scenario: str, split: str, scenes: int, seed: int = 0, width: int = 160,
                     height: int = 120, num_frames: int = 20, gaussians_per_object: int = 400, clean: bool = False,
                     rig: str = "table4", progress: bool = True, workers: int = 1, device: str = "cpu",
                     compress: bool = False, gamma_device: str | None = None) -> list[Path]:
    """Write ``scenes`` scenes to ``root/scenario/split/scene_XXXXX`` (finished scenes are kept).

    Scenes are numbered as the release numbers them, skipping the numbers the paper excluded
    (``RELEASE_EXCLUDED_SCENES``), so the reader's default skip list keeps every simulated scene.
    A scene depends only on its seed and the settings, not on ``workers`` (processes, one scene each).
    ``device`` and ``gamma_device``: as :func:`generate_scene` takes them.
    """
    if scenes < 1:
        raise ValueError(f"scenes: expected >= 1, got {scenes}")
    Cameras.from_rig(rig, width=width, height=height)  # checks the rig and size before any scene starts
    check_int("workers", workers)
    _check_devices(device, gamma_device)
    jobs = _scene_jobs(root, scenario, split, scenes, seed)
    settings = {"rig": rig, "width": width, "height": height, "num_frames": num_frames,
                "gaussians_per_object": gaussians_per_object, "clean": clean, "device": device, "compress": compress,
                "gamma_device": gamma_device}
    with hold_folder(root, "data root"):
        _run_jobs(jobs, settings, workers, progress, f"{scenario}/{split}")
    return [job[0] for job in jobs]


def generate_benchmark(root: Path, benchmark: str | dict, workers: int = 1, device: str = "cpu",
                       progress: bool = True, scenarios: list[str] | None = None, wait: bool = False,
                       gamma_device: str | None = None, seconds: dict | None = None) -> list[Path]:
    """Write every scenario and split of a benchmark under ``root`` (finished scenes are kept).

    ``scenarios``: only these of the benchmark's scenarios (None: all); the same scenes as a full build,
    which a later call for the others completes.

    ``benchmark``: a name of ``BENCHMARKS``, or a spec with the same keys (timings, tests).
    ``device`` and ``gamma_device``: as :func:`generate_scene` takes them; ``seconds``: a dict that gets
    the built scenes' phase seconds added (summed over scenes, as the line after the bar gives them).
    ``root/benchmark.json`` records the spec and the device kinds (``gamma_device`` only where it is
    another kind than ``device``); a root that holds another benchmark,
    version or device kind, or files but no record, is refused, since resuming into it would mix two datasets.
    A build holds the root's lock (another build into it is refused, or with ``wait`` waited for); a root
    already complete is only read.
    """
    if isinstance(benchmark, dict):
        missing = sorted({"name", "seed", "scenes", *_SCENE_SETTINGS} - set(benchmark))
        if missing:
            raise ValueError(f"benchmark: the spec lacks keys {missing}")
        spec = benchmark
    elif benchmark in BENCHMARKS:
        spec = BENCHMARKS[benchmark]
    else:
        raise ValueError(f"benchmark: expected one of {sorted(BENCHMARKS)} or a spec dict, got {benchmark!r}")
    _check_devices(device, gamma_device)
    check_int("workers", workers)
    variation = variation_from_spec(spec)  # a bad "variation" is refused before anything is written
    kinds = {"device": device.split(":")[0]}
    if gamma_device is not None and gamma_device.split(":")[0] != kinds["device"]:
        kinds["gamma_device"] = gamma_device.split(":")[0]
    manifest = json.loads(json.dumps({**spec, **kinds}))
    root = Path(root)
    unknown = sorted(set(scenarios or ()) - set(spec["scenes"]))
    if unknown:
        raise ValueError(f"scenarios: {unknown} not in {spec['name']!r} (it has {sorted(spec['scenes'])})")
    jobs = [job for scenario, splits in spec["scenes"].items() if scenarios is None or scenario in scenarios
            for split, count in splits.items() for job in _scene_jobs(root, scenario, split, count, spec["seed"])]
    record = root / "benchmark.json"
    if record.is_file() and json.loads(record.read_text()) == manifest and all(_is_finished(j[0]) for j in jobs):
        return [job[0] for job in jobs]  # complete: nothing to write, nothing to lock (a read-only cache too)
    existed = root.is_dir() and any(p.name != LOCK_NAME for p in root.iterdir())
    with hold_folder(root, "data root", wait=wait):  # one build a root; readers take only scene_<digits> folders
        if record.exists():
            found = json.loads(record.read_text())
            if found != manifest:
                differing = sorted(k for k in set(found) | set(manifest) if found.get(k) != manifest.get(k))
                raise ValueError(f"{root}: holds {found.get('name')!r} built on {_built_on(found)}, not "
                                 f"{spec['name']!r} on {_built_on(manifest)} (the specs differ in {differing}); "
                                 f"pass another output folder")
        elif existed:  # scenes of an unknown spec: resuming would keep them
            raise ValueError(f"{root}: not empty and without benchmark.json (not written by generate_benchmark); "
                             f"pass an empty or new output folder")
        else:
            with atomic_write(record) as tmp:
                tmp.write_text(json.dumps(manifest, indent=1))
        settings = {**{key: spec[key] for key in _SCENE_SETTINGS}, "device": device, "gamma_device": gamma_device,
                    "variation": variation.to_dict()}
        _run_jobs(jobs, settings, workers, progress, spec["name"], seconds)
    return [job[0] for job in jobs]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m warpgs.data.generate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--benchmark", choices=sorted(BENCHMARKS), help="a named benchmark: every scenario and split")
    p.add_argument("--scenario", choices=["bowling", "cube_stacks"])
    p.add_argument("--scenes", type=int)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--workers", type=int, default=1, help="processes, one scene at a time each")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (newton, its renderer and Gamma)")
    p.add_argument("--gamma-device", help="cpu, cuda or cuda:N: Gamma alone there (default: --device)")
    # Scene settings: a benchmark fixes them; for --scenario, unset means generate_dataset's default.
    p.add_argument("--split")
    p.add_argument("--seed", type=int)
    p.add_argument("--width", type=int, help="default 160")
    p.add_argument("--height", type=int, help="default 120")
    p.add_argument("--frames", type=int, dest="num_frames", help="gs/ frames per scene (rgb/ has 3 more), default 20")
    p.add_argument("--gaussians-per-object", type=int, help="default 400")
    p.add_argument("--rig", help="camera rig in assets/rigs, default table4")
    p.add_argument("--clean", action="store_true", default=None, help="no pose-estimate noise (debugging)")
    p.add_argument("--compress", action="store_true", default=None, help="deflate the .npz files")
    add_debug_flag(p)
    a = p.parse_args(argv)
    settings = {key: value for key, value in vars(a).items()
                if key not in ("benchmark", "scenario", "scenes", "out", "workers", "device", "gamma_device", "debug")
                and value is not None}
    if a.benchmark:
        if a.scenes is not None or settings:
            p.error("--benchmark fixes the scenes and their settings: pass only --out, --workers, --device, "
                    "--gamma-device and --scenario (one of its scenarios) with it")
        with one_line_errors(p, a.debug):
            generate_benchmark(a.out, a.benchmark, a.workers, a.device,
                               scenarios=[a.scenario] if a.scenario else None, gamma_device=a.gamma_device)
    elif a.scenario and a.scenes is not None:
        with one_line_errors(p, a.debug):
            generate_dataset(a.out, a.scenario, scenes=a.scenes, workers=a.workers, device=a.device,
                             gamma_device=a.gamma_device, **{"split": "train", **settings})
    else:
        p.error("expected --benchmark NAME, or --scenario and --scenes")


if __name__ == "__main__":
    main()
