"""Reader of the paper's released scene layout (and warpgs's simulated scenes, which use it too).

``warpgs.data.layout`` shows the layout, names its files (:class:`~warpgs.data.layout.SceneFiles`,
which this reader reads through) and writes them. The layout facts this reader relies on, as the
authors' loader reads the release: files are named by **video frame index**; a scene's first
frame is its smallest gs/ folder name, its gs/ frames are consecutive, and rgb/ and seg/ hold
the same frames plus three appended at the end. Arrays in params_coarse.npz carry a leading time
axis of 1; Gaussians whose Gamma is all zero are background and dropped; the colour map is the
union of obj_id_to_color over all cameras (one id per colour); obj_poses keys are the object's
colour as floats in [0, 1] joined by '_' (read as int(float * 255)), each a dict video frame ->
pose; per frame the pose comes from the camera with the lowest obj_poses_error; inputs and pseudo
labels are the reference frame's Gaussians moved by those poses. The scene numbers the paper
excluded are skipped by default. Pickles are read with the restricted unpickler only.

In code, frames are addressed by their offset from the scene's first frame
(``Scene.first_frame`` gives its video index): offset t is video frame first + t.
"""

from __future__ import annotations

import copy
import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from ..core.cameras import Cameras
from ..core.gaussians import Gaussians
from ..core.raster import assign_object_ids, denoise_object_ids, denoising_stages
from ..formats.imagefile import read_png
from ..formats.npzfile import load_npz
from ..model.rotations import matrix_to_quat, quat_multiply
from ..utils.checks import check_int
from .layout import (
    COLOUR_TABLE_KEY,
    EXTRA_IMAGE_FRAMES,
    GAMMA_KEY,
    GT_REQUIRED_KEYS,
    POSE_ERRORS_KEY,
    POSES_KEY,
    SceneFiles,
    colour_key,
)

__all__ = ["Scene", "Sample", "SceneDataset", "scene_folders", "scene_number", "RELEASE_EXCLUDED_SCENES"]


def _is_rigid(pose: np.ndarray, tol: float = 1e-3) -> bool:
    R = pose[:3, :3]
    return (np.abs(R @ R.T - np.eye(3)).max() < tol and abs(np.linalg.det(R) - 1) < tol
            and np.allclose(pose[3], [0, 0, 0, 1], atol=tol))


@dataclass
class Sample:
    """One training / evaluation window of a scene.

    gaussians: appearance and object ids of the reference frame's Gaussians (N of them).
    positions: (3 + K, N, 3) [m] pseudo-label positions at frames start .. start + 2 + K;
        the first three are the model's inputs.
    quats: (3 + K, N, 4) w, x, y, z rotations at the same frames.
    images: (K, C, H, W, 3) uint8 masked RGB of the K predicted frames (a quarter of float's bytes to
        pass from a loader worker and to the GPU; the loss takes them to [0, 1] on its device), or None
        for a dataset made with ``images=False``.
    labels: (K, C, H, W) int64 object labels of those frames (0 = background), or None for a dataset
        made with ``labels=False`` (training reads no seg images: the loss does not use them).
    cameras: the scene's C cameras.
    """

    scene: str
    start: int  # gs/ frame offset of the first input frame
    gaussians: Gaussians
    positions: torch.Tensor
    quats: torch.Tensor
    images: torch.Tensor | None
    labels: torch.Tensor | None
    cameras: Cameras


# A colour seg PNG may hold a few pixels of colours no object has (anti-aliased mask edges): read as
# background, reported once per scene. Past this share of a frame's non-black pixels the image is not
# this scene's mask (another colour map, a photo) and the scene is refused.
UNKNOWN_SEG_MAX_SHARE = 0.1
UNKNOWN_SEG_MIN_PIXELS = 50  # ... and more than this many (a view of a small sliver is mostly edges)
# gt/poses.npz key -> the name another generator (the vendored fixture's) gives it.
_GT_ALIASES = {"kinds": "object_kinds", "extents": "sizes", "velocities": "lin_vel"}


class Scene:
    """One scene folder; files are read when asked for.

    Frames are addressed by their **offset** t = 0 .. num_frames - 1 from the scene's first
    frame; ``first_frame`` is that frame's video index, the number its files carry on disk
    (``gs/<first_frame + t>/``, ``rgb/<cam>/<first_frame + t:05d>.png``, ``obj_poses[key][first_frame + t]``).
    gs/ holds frames 0 .. num_gs_frames - 1, rgb/ and seg/ three more. ``files`` names the folder's files.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_dir():
            raise ValueError(f"path: {self.path} is not a scene folder")
        self.name = self.path.name
        self.files = SceneFiles(self.path)
        self._unknown_seg_reported = False
        # The id denoising's knn stages, planned on the first frame read: its frames hold the same
        # Gaussians a frame, so one plan serves all (the plan was half of the denoising's time).
        self._id_stages: int | None = None
        self.cameras = Cameras.from_json(self.files.camera_meta)
        self._size = (self.cameras.width, self.cameras.height)
        gs = self.files.gs_frames()
        if not gs:
            raise ValueError(f"{self.path / 'gs'}: no frame folders (expected gs/<video frame index>/)")
        missing = sorted(set(range(gs[0], gs[-1] + 1)) - set(gs))
        if missing:
            raise ValueError(f"{self.path}: gs/ frames {gs[0]}..{gs[-1]} miss frame {missing[0]} "
                             f"({len(missing)} missing in all); a scene's frames must be consecutive")
        self.first_frame = gs[0]
        self.num_gs_frames = len(gs)
        self.num_frames = self.num_gs_frames + EXTRA_IMAGE_FRAMES
        self.rgb_files = self._frame_files("rgb")
        self.seg_files = self._frame_files("seg")
        self.object_colours = self._colours()
        self.poses, self.pose_found = self._poses()

    def video_frame(self, t: int) -> int:
        """The video frame index of offset ``t``."""
        return self.first_frame + t

    def gs_folder(self, t: int) -> Path:
        return self.files.gs_folder(self._gs_frame(t))

    def _gs_frame(self, t: int) -> int:
        """The video frame of gs/ offset ``t``, checked."""
        if not 0 <= t < self.num_gs_frames:
            raise ValueError(f"t: {self.path} has gs/ frames at offsets 0..{self.num_gs_frames - 1}, got {t}")
        return self.video_frame(t)

    # -- structure ----------------------------------------------------------------------
    def _frame_files(self, kind: str) -> list[list[Path]]:
        """Per camera, the files of video frames first_frame .. first_frame + num_frames - 1: exactly those."""
        files, expected = [], range(self.first_frame, self.first_frame + self.num_frames)
        for cam in self.cameras.names:
            found = self.files.image_frames(kind, cam)
            missing, extra = sorted(set(expected) - found), sorted(found - set(expected))
            if missing or extra:
                what = f"misses video frame {missing[0]} ({len(missing)} missing)" if missing else \
                    f"holds video frame {extra[0]} ({len(extra)} beyond the range)"
                raise ValueError(f"{self.path}: {kind}/{cam} {what}; expected frames {expected[0]}..{expected[-1]}: "
                                 f"the gs/ frames {expected[0]}..{expected[-1] - EXTRA_IMAGE_FRAMES} and three more")
            files.append([self.files.image(kind, cam, v) for v in expected])
        return files

    def _colours(self) -> np.ndarray:
        """(M, 3) uint8 seg colour of object index m (the object with id m + 1): the union of
        ``obj_id_to_color`` over every camera of the first gs/ frame."""
        path = self.files.object_ids(self.first_frame)
        table = load_npz(path).get(COLOUR_TABLE_KEY)
        if not isinstance(table, dict) or not table:
            raise ValueError(f"{path}: no obj_id_to_color dict (camera -> [(object id, [r, g, b]), ...])")
        by_colour: dict[tuple, int] = {}
        for cam, entries in table.items():
            try:
                pairs = [(int(i), tuple(int(c) for c in rgb)) for i, rgb in entries]
            except (TypeError, ValueError) as e:
                raise ValueError(f"{path}: obj_id_to_color[{cam!r}] entries must be (id, [r, g, b]) ({e})") from e
            for i, rgb in pairs:
                if len(rgb) != 3 or not all(0 <= c <= 255 for c in rgb):
                    raise ValueError(f"{path}: obj_id_to_color[{cam!r}]: colour {list(rgb)} "
                                     "is not an RGB triple 0..255")
                if by_colour.setdefault(rgb, i) != i:
                    raise ValueError(f"{path}: obj_id_to_color gives colour {list(rgb)} two ids, "
                                     f"{by_colour[rgb]} and {i} (camera {cam!r})")
        by_id: dict[int, tuple] = {}
        for rgb, i in by_colour.items():
            if by_id.setdefault(i, rgb) != rgb:
                raise ValueError(f"{path}: obj_id_to_color gives object {i} two colours, "
                                 f"{list(by_id[i])} and {list(rgb)}")
        if sorted(by_id) != list(range(1, len(by_id) + 1)):
            raise ValueError(f"{path}: obj_id_to_color ids must be 1..M, got {sorted(by_id)}")
        return np.array([by_id[i] for i in sorted(by_id)], dtype=np.uint8)

    @property
    def num_objects(self) -> int:
        return len(self.object_colours)

    def _object_of_key(self, key, path: Path) -> int:
        """Object index of an obj_poses colour key (channels as floats in [0, 1], read as int(float * 255))."""
        try:
            rgb = tuple(int(float(c) * 255) for c in str(key).split("_"))
        except ValueError:
            rgb = ()
        match = np.flatnonzero((self.object_colours == rgb).all(1)) if len(rgb) == 3 else []
        if len(match) != 1:
            known = ", ".join(colour_key(c) for c in self.object_colours)
            raise ValueError(f"{path}: obj_poses key {key!r} matches no object colour of obj_id_to_color ({known})")
        return int(match[0])

    def _poses(self) -> tuple[np.ndarray, np.ndarray]:
        """(F, M, 4, 4) world-from-object poses, each frame from the camera with the lowest error,
        and (F, M) whether any camera had one; missing frames hold the nearest found pose."""
        f, m = self.num_frames, self.num_objects
        best = np.full((f, m), np.inf)
        poses = np.tile(np.eye(4), (f, m, 1, 1))
        for cam in self.cameras.names:
            path = self.files.object_poses(cam)
            if not path.exists():
                continue
            data = load_npz(path)
            table, errors = data.get(POSES_KEY), data.get(POSE_ERRORS_KEY)
            if not isinstance(table, dict) or not isinstance(errors, dict):
                raise ValueError(f"{path}: obj_poses and obj_poses_error must be dicts keyed by colour")
            for key, per_frame in table.items():
                obj = self._object_of_key(key, path)
                err = errors.get(key)
                if not isinstance(per_frame, dict) or not isinstance(err, dict):
                    raise ValueError(f"{path}: obj_poses[{key!r}] and obj_poses_error[{key!r}] must be dicts "
                                     f"video frame -> 4x4 pose / error")
                for frame, pose in per_frame.items():
                    t = int(frame) - self.first_frame
                    if not 0 <= t < f:
                        continue  # outside the scene's frame range: not used
                    pose = np.asarray(pose, dtype=np.float64)
                    if pose.shape != (4, 4) or not np.isfinite(pose).all() or not _is_rigid(pose):
                        raise ValueError(f"{path}: obj_poses[{key!r}][{frame}] is not a finite rigid 4x4 pose "
                                         f"(rotation orthonormal with det +1, last row 0 0 0 1)")
                    if frame not in err:
                        raise ValueError(f"{path}: obj_poses_error[{key!r}] has no error for frame {frame}")
                    e = float(err[frame])
                    if e < best[t, obj]:
                        best[t, obj], poses[t, obj] = e, pose
        found = np.isfinite(best)
        for obj in range(m):
            have = np.flatnonzero(found[:, obj])
            if len(have):
                nearest = have[np.abs(np.arange(f)[:, None] - have[None]).argmin(1)]
                poses[:, obj] = poses[nearest, obj]
            else:
                warnings.warn(f"{self.path}: no camera has a pose of object {obj + 1} "
                              f"(colour {colour_key(self.object_colours[obj])}); it stays where it is", stacklevel=3)
        return poses, found

    # -- per-frame data -----------------------------------------------------------------
    def gaussians(self, t: int, id_mode: str = "vote") -> Gaussians:
        """Frame ``t``'s Gaussians (float32) with object ids (vote: (N,) hard, then denoised by their
        neighbourhoods, ``denoise_object_ids``; soft: (N, M) as Gamma gives them), background dropped.

        Gamma may have more object columns than obj_id_to_color has objects (zero padded, as the
        release pads to its largest object count), never fewer.
        """
        video_frame = self._gs_frame(t)
        g = Gaussians.load(self.files.gaussians(video_frame)).to(dtype=torch.float32)
        path = self.files.object_ids(video_frame)
        gamma = load_npz(path).get(GAMMA_KEY)
        if not isinstance(gamma, np.ndarray) or gamma.ndim != 3 or gamma.shape[0] != len(g):
            raise ValueError(f"{path}: gaussian_ids_to_object_ids must be (N={len(g)}, C, M)")
        m = self.num_objects
        if gamma.shape[2] < m:
            raise ValueError(f"{path}: gaussian_ids_to_object_ids has {gamma.shape[2]} object columns, "
                             f"obj_id_to_color has {m} objects")
        gamma = torch.from_numpy(np.ascontiguousarray(gamma, dtype=np.float32))
        if gamma[:, :, m:].any():
            raise ValueError(f"{path}: gaussian_ids_to_object_ids scores objects {m + 1}..{gamma.shape[2]}, "
                             f"which obj_id_to_color does not have (it has {m})")
        gamma = gamma[:, :, :m]
        keep = gamma.flatten(1).amax(1) > 0
        if not bool(keep.any()):
            raise ValueError(f"{path}: every Gaussian has zero scores (all background): the frame has no objects")
        g = g.subset(keep)
        ids = assign_object_ids(gamma[keep], mode=id_mode)
        if id_mode == "vote":  # every kept Gaussian has a view that saw it, so ids >= 0
            if self._id_stages is None:
                self._id_stages = denoising_stages(g.means)
            ids = denoise_object_ids(g.means, ids, stages=self._id_stages)
        return g.replace(object_ids=ids)

    def rgb(self, t: int) -> torch.Tensor:
        """(C, H, W, 3) uint8 RGB of frame ``t``, as the PNGs hold it."""
        ims = [cv2.cvtColor(read_png(f[t], self._size, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) for f in self.rgb_files]
        return torch.from_numpy(np.stack(ims))

    def images(self, t: int) -> torch.Tensor:
        """(C, H, W, 3) float RGB in [0, 1] of frame ``t``."""
        return self.rgb(t).float() / 255.0

    def labels(self, t: int) -> torch.Tensor:
        """(C, H, W) int64 labels 0..M of frame ``t`` from colour-coded (or single-channel label) seg PNGs."""
        out = []
        for files in self.seg_files:
            seg = read_png(files[t], self._size)
            if seg.dtype != np.uint8 and seg.ndim == 3:
                raise ValueError(f"{files[t]}: colour seg image has dtype {seg.dtype}, expected uint8")
            if seg.ndim == 2:
                lab = seg.astype(np.int64)
            else:  # BGR pixels and object colours as 24-bit keys, matched by a search in the sorted colours
                bgr = seg[..., :3].astype(np.int64)
                keys = (bgr[..., 2] << 16) | (bgr[..., 1] << 8) | bgr[..., 0]
                colours = self.object_colours.astype(np.int64)
                known = (colours[:, 0] << 16) | (colours[:, 1] << 8) | colours[:, 2]
                order = np.argsort(known)
                at = np.minimum(np.searchsorted(known[order], keys), len(known) - 1)
                lab = np.where(known[order][at] == keys, order[at] + 1, 0)
                self._check_unknown_colours(files[t], keys, lab)
            if lab.max() > self.num_objects:
                raise ValueError(f"{files[t]}: label {lab.max()} > {self.num_objects} objects")
            out.append(lab)
        return torch.from_numpy(np.stack(out))

    def _check_unknown_colours(self, path: Path, keys: np.ndarray, labels: np.ndarray) -> None:
        foreground = int(np.count_nonzero(keys))
        unknown = int(np.count_nonzero((keys != 0) & (labels == 0)))
        if not unknown:
            return
        if unknown > max(UNKNOWN_SEG_MAX_SHARE * foreground, UNKNOWN_SEG_MIN_PIXELS):
            raise ValueError(f"{path}: {unknown} of its {foreground} non-black pixels have colours no object of "
                             f"obj_id_to_color has (more than {UNKNOWN_SEG_MAX_SHARE:.0%} and "
                             f"{UNKNOWN_SEG_MIN_PIXELS}: not this scene's mask)")
        if not self._unknown_seg_reported:
            self._unknown_seg_reported = True
            warnings.warn(f"{path}: {unknown} of {foreground} non-black seg pixels have colours no object has; "
                          f"read as background (reported once for {self.name})", stacklevel=3)

    def depth(self, t: int) -> torch.Tensor | None:
        """(C, H, W) camera depth [m] (0 = none) of frame ``t`` when depth/ exists, else None."""
        if not (self.path / "depth").is_dir():
            return None
        ims = []
        for cam in self.cameras.names:
            path = self.files.image("depth", cam, self.video_frame(t))
            im = read_png(path, self._size, dtype=np.uint16)
            if im.ndim != 2:
                raise ValueError(f"{path}: depth PNGs must be single-channel uint16 [mm], got {im.shape[2]} channels")
            ims.append(im)
        return torch.from_numpy(np.stack(ims).astype(np.float32) / 1000.0)

    def ground_truth(self) -> dict | None:
        """gt/poses.npz arrays and gt/sim_params.json for simulated scenes, else None.

        Keys: ``poses`` (F, M, 4, 4) world-from-object, ``kinds`` (M,) "ball" / "pin" / "cube",
        ``extents`` (M, 3) full sizes [m], ``velocities`` (F, M, 3) [m/s] when present; other
        generators' names for them (object_kinds, sizes, lin_vel) are accepted.
        """
        path = self.files.gt_poses
        if not path.exists():
            return None
        gt = load_npz(path)
        for name, alias in _GT_ALIASES.items():
            if name not in gt and alias in gt:
                gt[name] = gt[alias]
        missing = [k for k in GT_REQUIRED_KEYS if k not in gt]
        if missing:
            raise ValueError(f"{path}: missing keys {missing}")
        poses = gt["poses"]
        if not isinstance(poses, np.ndarray) or poses.shape != (self.num_frames, self.num_objects, 4, 4):
            raise ValueError(f"{path}: poses has shape {getattr(poses, 'shape', None)}, "
                             f"expected ({self.num_frames}, {self.num_objects}, 4, 4)")
        params = self.files.sim_params
        gt["sim_params"] = json.loads(params.read_text()) if params.exists() else {}
        return gt

    def moved(self, g: Gaussians, reference: int, frames) -> tuple[torch.Tensor, torch.Tensor]:
        """Reference-frame Gaussians moved by the object poses to ``frames``: (F, N, 3), (F, N, 4)."""
        ids = g.object_ids if g.object_ids.ndim == 1 else g.object_ids.argmax(1)
        P = torch.from_numpy(self.poses)  # (F, M, 4, 4) float64
        rel = P[list(frames)] @ torch.linalg.inv(P[reference])[None]  # (F, M, 4, 4)
        R, t = rel[:, ids, :3, :3].float(), rel[:, ids, :3, 3].float()
        x = torch.einsum("fnij,nj->fni", R, g.means) + t
        q = quat_multiply(matrix_to_quat(R), torch.nn.functional.normalize(g.quats, dim=1).expand(len(frames), -1, -1))
        return x, q


# Scene numbers the paper excluded from the release's scenes (the authors' loader's skip list):
# 297 bowling and 232 cube-stack scenes were released, the paper used 292 and 210.
RELEASE_EXCLUDED_SCENES = {
    "bowling": frozenset({13, 48, 50, 127, 128, 130, 141}),
    "cube_stacks": frozenset({36, 72, 74, 75, 78, 81, 82, 83, 105, 106, 124, 130, 131, 133, 161, 162, 163, 174, 191,
                              193, 208, 234}),
}


def scene_number(path: Path) -> int | None:
    """The number of a ``scene_XXXXX`` folder, None for other names."""
    head, _, number = path.name.partition("_")
    return int(number) if head == "scene" and number.isdigit() else None


def scene_folders(folder: Path) -> list[Path]:
    """The scene folders of a split folder, by name: the release's ``scene_<digits>`` only (never a build's
    ``scene_XXXXX.tmp-<pid>``, nor other files)."""
    return sorted(p for p in Path(folder).glob("scene_*") if scene_number(p) is not None and p.is_dir())


class SceneDataset(torch.utils.data.Dataset):
    """Training / evaluation windows over every scene of ``root/scenario/split``.

    A window starts at a gs/ frame offset s and spans frames s .. s + 2 + K (inputs s, s+1, s+2;
    K predicted frames, whose images and labels it carries).

    Args:
        root: dataset root (the layout above).
        scenario: "bowling", "cube_stacks" or any folder name under root.
        split: "train" or "test".
        future: K, the frames predicted per window.
        id_mode: "vote" (hard ids) or "soft".
        min_gs_frames: scenes with fewer gs/ frames are skipped with a message (at least ``future``,
            the shortest scene that has one window).
        include_excluded: also read the scene numbers the paper excluded from the release
            (``RELEASE_EXCLUDED_SCENES``); by default they are skipped and their count reported.
        verbose: print what was skipped.
        images, labels: read each window's rgb images and its seg images as labels (``Sample.images``,
            ``Sample.labels``; None otherwise: training without the rendering loss reads neither).
    """

    def __init__(self, root: str | Path, scenario: str, split: str, future: int = 3, id_mode: str = "vote",
                 min_gs_frames: int | None = None, include_excluded: bool = False, verbose: bool = True,
                 images: bool = True, labels: bool = True):
        folder = Path(root) / scenario / split
        if not folder.is_dir():
            raise ValueError(f"root: {folder} does not exist (expected <root>/<scenario>/<split>/scene_*)")
        if id_mode not in ("vote", "soft"):
            raise ValueError(f"id_mode: expected 'vote' or 'soft', got {id_mode!r}")
        future = check_int("future", future)
        min_gs_frames = check_int("min_gs_frames", future if min_gs_frames is None else min_gs_frames, future,
                                  why="at least future")
        paths = scene_folders(folder)
        if not paths:
            raise ValueError(f"root: no scene_<digits> folders in {folder}")
        excluded = set() if include_excluded else RELEASE_EXCLUDED_SCENES.get(scenario, frozenset())
        kept = [p for p in paths if scene_number(p) not in excluded]
        self.skipped: dict[str, str] = {p.name: "excluded by the paper" for p in paths if p not in kept}
        self.scenes = []
        for path in kept:
            scene = Scene(path)
            if scene.num_gs_frames < min_gs_frames:
                self.skipped[path.name] = f"{scene.num_gs_frames} gs/ frames, fewer than the {min_gs_frames} needed"
                if verbose:
                    print(f"{folder}: skipping {path.name}: {self.skipped[path.name]}")
                continue
            self.scenes.append(scene)
        n_excluded = len(paths) - len(kept)
        if verbose and n_excluded:
            print(f"{folder}: skipped {n_excluded} scene(s) the paper excluded from the release "
                  f"(include_excluded=True reads them)")
        if not self.scenes:
            raise ValueError(f"root: no usable scene in {folder} ({len(paths)} found; skipped: {self.skipped})")
        self.future, self.id_mode, self.with_images, self.with_labels = future, id_mode, images, labels
        self._index(self.scenes)

    def _index(self, scenes: list[Scene]) -> None:
        """Use ``scenes``: their window counts and the (scene, start offset) of every window."""
        self.scenes = scenes
        self.window_counts = [scene.num_gs_frames - self.future + 1 for scene in scenes]
        self.windows = [(i, s) for i, n in enumerate(self.window_counts) for s in range(n)]

    def subset(self, scene_indices, min_gs_frames: int | None = None) -> "SceneDataset":
        """The same dataset over some of its scenes (e.g. scenes held back for validation); scenes with
        fewer than ``min_gs_frames`` gs/ frames are left out."""
        scenes = [self.scenes[i] for i in scene_indices
                  if min_gs_frames is None or self.scenes[i].num_gs_frames >= min_gs_frames]
        if not scenes:
            raise ValueError(f"scene_indices: no scene of {[self.scenes[i].name for i in scene_indices]} is usable")
        out = copy.copy(self)
        out._index(scenes)
        return out

    def __len__(self) -> int:
        return len(self.windows)

    def sample(self, scene_index: int, start: int) -> Sample:
        """The window of scene ``scene_index`` starting at gs/ frame offset ``start``."""
        scene = self.scenes[scene_index]
        g = scene.gaussians(start, self.id_mode)
        frames = range(start, start + 3 + self.future)
        x, q = scene.moved(g, start, frames)
        targets = frames[3:]
        images = torch.stack([scene.rgb(f) for f in targets]) if self.with_images else None
        labels = torch.stack([scene.labels(f) for f in targets]) if self.with_labels else None
        return Sample(scene.name, start, g, x, q, images, labels, scene.cameras)

    def __getitem__(self, index: int) -> Sample:
        return self.sample(*self.windows[index])
