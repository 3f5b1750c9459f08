"""Reader of the paper's released scene layout (and warpgs's simulated scenes, which use it too).

```
<root>/<scenario>/<split>/scene_XXXXX/
  camera_meta.json                 calibration (warpgs.Cameras.from_json)
  rgb/<cam_id>/00000.png ...       foreground-masked RGB, 3 frames more than gs/
  seg/<cam_id>/00000.png ...       object masks, colour coded (obj_id_to_color) or single-channel labels
  obj_poses/<cam_id>/obj_poses.npz per-camera object pose estimates and their errors (pickled dicts)
  gs/<frame>/params_coarse.npz     Gaussians of that frame (warpgs.Gaussians.load)
  gs/<frame>/gs_soft_ids_coarse.npz  rendering-contribution scores Gamma (N, C, M), obj_id_to_color
  depth/<cam_id>/*.png, gt/        optional (uint16 mm depth; simulation ground truth)
```
Known details of the paper's loader, followed here: arrays in params_coarse.npz
carry a leading time axis of 1; Gaussians whose Gamma is all zero are
background and dropped; obj_poses keys are the object's colour as floats in
[0, 1] joined by '_'; per frame the pose comes from the camera with the lowest
error; inputs and pseudo labels are the reference frame's Gaussians moved by
those poses. Pickles are read with the restricted unpickler only.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from ..cameras import Cameras
from ..gaussians import Gaussians
from ..model.rotations import matrix_to_quat, quat_multiply
from ..render import assign_object_ids
from ..npzfile import load_npz

__all__ = ["Scene", "Sample", "SceneDataset", "colour_key"]


def colour_key(rgb) -> str:
    """The obj_poses key of a seg colour: each channel as str(c / 255), joined by '_'."""
    return "_".join(str(int(c) / 255) for c in rgb)


def _read_png(path: Path, size: tuple[int, int], flags=cv2.IMREAD_UNCHANGED, dtype=None) -> np.ndarray:
    """An image of ``size`` (width, height), optionally of one ``dtype``; ValueError naming the file otherwise."""
    image = cv2.imread(str(path), flags)
    if image is None:
        raise ValueError(f"{path}: not a readable image")
    if (image.shape[1], image.shape[0]) != size:
        raise ValueError(f"{path}: image is {image.shape[1]}x{image.shape[0]}, the cameras are {size[0]}x{size[1]}")
    if dtype is not None and image.dtype != dtype:
        raise ValueError(f"{path}: image has dtype {image.dtype}, expected {np.dtype(dtype)}")
    return image


@dataclass
class Sample:
    """One training / evaluation window of a scene.

    gaussians: appearance and object ids of the reference frame's Gaussians (N of them).
    positions: (3 + K, N, 3) [m] pseudo-label positions at frames start .. start + 2 + K;
        the first three are the model's inputs.
    quats: (3 + K, N, 4) w, x, y, z rotations at the same frames.
    images: (K, C, H, W, 3) masked RGB of the K predicted frames, in [0, 1].
    labels: (K, C, H, W) int64 object labels of those frames (0 = background).
    cameras: the scene's C cameras.
    """

    scene: str
    start: int
    gaussians: Gaussians
    positions: torch.Tensor
    quats: torch.Tensor
    images: torch.Tensor
    labels: torch.Tensor
    cameras: Cameras


# gt/poses.npz key -> the name another generator (the vendored fixture's) gives it.
_GT_ALIASES = {"kinds": "object_kinds", "extents": "sizes", "velocities": "lin_vel"}


class Scene:
    """One scene folder; files are read when asked for."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_dir():
            raise ValueError(f"path: {self.path} is not a scene folder")
        self.name = self.path.name
        self.cameras = Cameras.from_json(self.path / "camera_meta.json")
        self._size = (self.cameras.width, self.cameras.height)
        gs_dirs = [p for p in (self.path / "gs").glob("*") if p.is_dir() and p.name.isdigit()]
        self.gs_frames = sorted(int(p.name) for p in gs_dirs)
        if not self.gs_frames or self.gs_frames != list(range(len(self.gs_frames))):
            raise ValueError(f"{self.path / 'gs'}: expected frame folders 0..F-1, got {self.gs_frames[:5]}...")
        self.rgb_files = self._frame_files("rgb")
        self.seg_files = self._frame_files("seg")
        n_rgb = len(self.rgb_files[0])
        if any(len(f) != n_rgb for f in self.rgb_files + self.seg_files):
            raise ValueError(f"{self.path}: cameras or rgb/seg disagree on the number of frames")
        if n_rgb != len(self.gs_frames) + 3:
            raise ValueError(f"{self.path}: rgb/ has {n_rgb} frames, expected gs/ frames + 3 = {len(self.gs_frames) + 3}")
        self.num_frames = n_rgb
        ids = load_npz(self.path / "gs" / "0" / "gs_soft_ids_coarse.npz")
        self.object_colours = self._colours(ids)
        self.poses, self.pose_found = self._poses()

    # -- structure ----------------------------------------------------------------------
    def _frame_files(self, kind: str) -> list[list[Path]]:
        files = []
        for cam in self.cameras.names:
            folder = self.path / kind / cam
            found = sorted(folder.glob("*.png"))
            if not found:
                raise ValueError(f"{folder}: no frames")
            files.append(found)
        return files

    def _colours(self, ids: dict) -> np.ndarray:
        """(M, 3) uint8 seg colour of object index m (the object with id m + 1)."""
        table = ids.get("obj_id_to_color")
        if not isinstance(table, dict) or not table:
            raise ValueError(f"{self.path}: gs_soft_ids_coarse.npz has no obj_id_to_color dict")
        entries = next(iter(table.values()))
        try:
            pairs = sorted((int(i), tuple(int(c) for c in rgb)) for i, rgb in entries)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{self.path}: obj_id_to_color entries must be (id, [r, g, b]) ({e})") from e
        if [i for i, _ in pairs] != list(range(1, len(pairs) + 1)):
            raise ValueError(f"{self.path}: obj_id_to_color ids must be 1..M, got {[i for i, _ in pairs]}")
        return np.array([rgb for _, rgb in pairs], dtype=np.uint8)

    @property
    def num_objects(self) -> int:
        return len(self.object_colours)

    def _poses(self) -> tuple[np.ndarray, np.ndarray]:
        """(F, M, 4, 4) world-from-object poses, each frame from the camera with the lowest error,
        and (F, M) whether any camera had one; missing frames hold the nearest found pose."""
        f, m = self.num_frames, self.num_objects
        best = np.full((f, m), np.inf)
        poses = np.tile(np.eye(4), (f, m, 1, 1))
        for cam in self.cameras.names:
            path = self.path / "obj_poses" / cam / "obj_poses.npz"
            if not path.exists():
                continue
            data = load_npz(path)
            table, errors = data.get("obj_poses"), data.get("obj_poses_error", {})
            if not isinstance(table, dict):
                raise ValueError(f"{path}: obj_poses must be a dict keyed by colour")
            for obj, rgb in enumerate(self.object_colours):
                per_frame = table.get(colour_key(rgb), {})
                err = errors.get(colour_key(rgb), {}) if isinstance(errors, dict) else {}
                for frame, pose in per_frame.items():
                    frame = int(frame)
                    pose = np.asarray(pose, dtype=np.float64)
                    if not 0 <= frame < f or pose.shape != (4, 4) or not np.isfinite(pose).all():
                        raise ValueError(f"{path}: bad pose for object {obj} at frame {frame}")
                    e = float(err.get(frame, 0.0))
                    if e < best[frame, obj]:
                        best[frame, obj], poses[frame, obj] = e, pose
        found = np.isfinite(best)
        for obj in range(m):
            have = np.flatnonzero(found[:, obj])
            if len(have):
                nearest = have[np.abs(np.arange(f)[:, None] - have[None]).argmin(1)]
                poses[:, obj] = poses[nearest, obj]
        return poses, found

    # -- per-frame data -----------------------------------------------------------------
    def gaussians(self, frame: int, id_mode: str = "vote") -> Gaussians:
        """Frame ``frame``'s Gaussians with object ids (vote: (N,) hard; soft: (N, M)), background dropped."""
        folder = self.path / "gs" / str(frame)
        g = Gaussians.load(folder / "params_coarse.npz")
        gamma = load_npz(folder / "gs_soft_ids_coarse.npz").get("gaussian_ids_to_object_ids")
        if not isinstance(gamma, np.ndarray) or gamma.ndim != 3 or gamma.shape[0] != len(g):
            raise ValueError(f"{folder / 'gs_soft_ids_coarse.npz'}: gaussian_ids_to_object_ids must be (N={len(g)}, C, M)")
        gamma = torch.from_numpy(np.ascontiguousarray(gamma, dtype=np.float32))
        keep = gamma.flatten(1).amax(1) > 0
        g = g.subset(keep)
        ids = assign_object_ids(gamma[keep], mode=id_mode)
        return g.replace(object_ids=ids.clamp_min(0) if id_mode == "vote" else ids)

    def images(self, frame: int) -> torch.Tensor:
        """(C, H, W, 3) float RGB in [0, 1]."""
        ims = [cv2.cvtColor(_read_png(f[frame], self._size, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) for f in self.rgb_files]
        return torch.from_numpy(np.stack(ims)).float() / 255.0

    def labels(self, frame: int) -> torch.Tensor:
        """(C, H, W) int64 labels 0..M from colour-coded (or single-channel label) seg PNGs."""
        out = []
        for files in self.seg_files:
            seg = _read_png(files[frame], self._size)
            if seg.dtype != np.uint8 and seg.ndim == 3:
                raise ValueError(f"{files[frame]}: colour seg image has dtype {seg.dtype}, expected uint8")
            if seg.ndim == 2:
                lab = seg.astype(np.int64)
            else:
                rgb = cv2.cvtColor(seg[..., :3], cv2.COLOR_BGR2RGB)
                lab = np.zeros(rgb.shape[:2], dtype=np.int64)
                for m, colour in enumerate(self.object_colours):
                    lab[(rgb == colour).all(-1)] = m + 1
            if lab.max() > self.num_objects:
                raise ValueError(f"{files[frame]}: label {lab.max()} > {self.num_objects} objects")
            out.append(lab)
        return torch.from_numpy(np.stack(out))

    def depth(self, frame: int) -> torch.Tensor | None:
        """(C, H, W) camera depth [m] (0 = none) when depth/ exists, else None."""
        if not (self.path / "depth").is_dir():
            return None
        ims = []
        for cam in self.cameras.names:
            path = self.path / "depth" / cam / self.rgb_files[0][frame].name
            im = _read_png(path, self._size, dtype=np.uint16)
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
        if not (self.path / "gt" / "poses.npz").exists():
            return None
        gt = load_npz(self.path / "gt" / "poses.npz")
        for name, alias in _GT_ALIASES.items():
            if name not in gt and alias in gt:
                gt[name] = gt[alias]
        missing = [k for k in ("poses", "kinds", "extents") if k not in gt]
        if missing:
            raise ValueError(f"{self.path / 'gt' / 'poses.npz'}: missing keys {missing}")
        poses = gt["poses"]
        if not isinstance(poses, np.ndarray) or poses.shape != (self.num_frames, self.num_objects, 4, 4):
            raise ValueError(f"{self.path / 'gt' / 'poses.npz'}: poses has shape {getattr(poses, 'shape', None)}, "
                             f"expected ({self.num_frames}, {self.num_objects}, 4, 4)")
        params = self.path / "gt" / "sim_params.json"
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


class SceneDataset(torch.utils.data.Dataset):
    """Training / evaluation windows over every scene of ``root/scenario/split``.

    Args:
        root: dataset root (the layout above).
        scenario: "bowling", "cube_stacks" or any folder name under root.
        split: "train" or "test".
        future: K, the frames predicted per window.
        id_mode: "vote" (hard ids) or "soft".
    """

    def __init__(self, root: str | Path, scenario: str, split: str, future: int = 3, id_mode: str = "vote"):
        folder = Path(root) / scenario / split
        if not folder.is_dir():
            raise ValueError(f"root: {folder} does not exist (expected <root>/<scenario>/<split>/scene_*)")
        if id_mode not in ("vote", "soft"):
            raise ValueError(f"id_mode: expected 'vote' or 'soft', got {id_mode!r}")
        if isinstance(future, bool) or not isinstance(future, int) or future < 1:
            raise ValueError(f"future: expected an int >= 1, got {future!r}")
        self.scenes = [Scene(p) for p in sorted(folder.glob("scene_*")) if p.is_dir()]
        if not self.scenes:
            raise ValueError(f"root: no scene_* folders in {folder}")
        self.future, self.id_mode = future, id_mode
        self.windows = [(i, s) for i, sc in enumerate(self.scenes) for s in range(len(sc.gs_frames) - future + 1)]

    def __len__(self) -> int:
        return len(self.windows)

    def sample(self, scene_index: int, start: int) -> Sample:
        scene = self.scenes[scene_index]
        g = scene.gaussians(start, self.id_mode)
        frames = range(start, start + 3 + self.future)
        x, q = scene.moved(g, start, frames)
        targets = frames[3:]
        return Sample(scene.name, start, g, x, q, torch.stack([scene.images(f) for f in targets]),
                      torch.stack([scene.labels(f) for f in targets]), scene.cameras)

    def __getitem__(self, index: int) -> Sample:
        return self.sample(*self.windows[index])
