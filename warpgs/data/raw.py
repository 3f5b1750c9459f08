"""Raw multi-view recordings: what ``python -m warpgs.prepare`` turns into a scene.

The learned front ends of the paper's pipeline (video object masks, 2D point
tracks, stereo depth) run elsewhere; a raw scene holds their outputs::

    RAW_SCENE/
      camera_meta.json          calibration, as in the scene layout: {"h", "w", "cam_id", "k", "w2c"}
      rgb/<cam>/<frame>.png     RGB frames (frame = integer file stem, the video frame index, e.g. 00035.png;
                                the scene starts at the smallest, and column t of the tracks is frame start + t)
      depth/<cam>/<frame>.png   uint16 z-depth [mm] (0 = unknown), or <frame>.npy float [m] (stereo output)
      masks/<cam>/<frame>.png   object masks: single-channel labels (0 = background) or colour
                                PNGs (black = background); ids consistent in time within a
                                camera (a video mask tracker's output) but not across cameras
      tracks/<cam>.npz          xy (P, T, 2) float pixel positions, visible (P, T) bool

A frame missing for a camera (in rgb/, depth/ or masks/) leaves that camera out at that
frame. :func:`simulate_raw_scene` writes raw scenes from simulated ones (their ground
truth gives the tracks), with per-camera shuffled mask ids and noisy tracks.
"""

from __future__ import annotations

import os
import shutil
import warnings
from pathlib import Path

import cv2
import numpy as np
import torch

from ..core.cameras import Cameras
from ..formats.imagefile import read_png, write_png
from ..formats.npzfile import load_npz
from ..utils.atomic import atomic_write
from .scene import Scene

__all__ = ["RawScene", "simulate_raw_scene"]


class RawScene:
    """One raw scene folder (see the module docstring); frames are read when asked for."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.is_dir():
            raise ValueError(f"path: {self.path} is not a folder")
        meta = self.path / "camera_meta.json"
        if not meta.exists():
            raise ValueError(f"{self.path}: no camera_meta.json (the calibration)")
        self.cameras = Cameras.from_json(meta)
        self._size = (self.cameras.width, self.cameras.height)
        frames = set()
        for cam in self.cameras.names:
            frames |= {int(p.stem) for p in (self.path / "rgb" / cam).glob("*.png") if p.stem.isdigit()}
        if not frames:
            raise ValueError(f"{self.path / 'rgb'}: no frames (expected rgb/<cam>/<frame>.png)")
        # Frames are numbered by video frame (as in the release): offset t is file stem first_frame + t.
        self.first_frame = min(frames)
        self.num_frames = max(frames) - self.first_frame + 1
        self.tracks = [self._tracks(cam) for cam in self.cameras.names]

    def _tracks(self, cam: str) -> tuple[np.ndarray, np.ndarray] | None:
        path = self.path / "tracks" / f"{cam}.npz"
        if not path.exists():
            warnings.warn(f"{path}: missing; poses of camera {cam} start from the previous frame's pose", stacklevel=3)
            return None
        data = load_npz(path)
        xy, visible = data.get("xy"), data.get("visible")
        if not isinstance(xy, np.ndarray) or xy.ndim != 3 or xy.shape[2] != 2:
            raise ValueError(f"{path}: xy must be a (P, T, 2) array of pixel positions")
        if not isinstance(visible, np.ndarray) or visible.shape != xy.shape[:2]:
            raise ValueError(f"{path}: visible must be a (P, T) array matching xy {xy.shape[:2]}")
        xy = xy.astype(np.float64)
        visible = visible.astype(bool) & np.isfinite(xy).all(-1)
        return xy, visible

    def _file(self, kind: str, cam: str, frame: int, suffix: str = ".png") -> Path | None:
        """The file of frame offset ``frame``, or None where it is missing."""
        video = self.first_frame + frame
        for name in (f"{video:05d}{suffix}", f"{video}{suffix}"):
            path = self.path / kind / cam / name
            if path.exists():
                return path
        return None

    def rgb(self, view: int, frame: int) -> np.ndarray | None:
        """(H, W, 3) uint8 RGB, or None where the frame is missing."""
        path = self._file("rgb", self.cameras.names[view], frame)
        return None if path is None else cv2.cvtColor(read_png(path, self._size, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

    def depth(self, view: int, frame: int) -> np.ndarray | None:
        """(H, W) float32 depth [m] (0 = unknown), or None where missing."""
        cam = self.cameras.names[view]
        npy = self._file("depth", cam, frame, ".npy")
        if npy is not None:
            d = np.load(npy, allow_pickle=False)
            if d.shape != (self._size[1], self._size[0]):
                raise ValueError(f"{npy}: depth is {d.shape}, the cameras are {self._size[1]}x{self._size[0]}")
            d = d.astype(np.float32)
            return np.where(np.isfinite(d) & (d > 0), d, 0).astype(np.float32)
        path = self._file("depth", cam, frame)
        if path is None:
            return None
        im = read_png(path, self._size, dtype=np.uint16)
        if im.ndim != 2:
            raise ValueError(f"{path}: depth PNGs must be single-channel uint16 [mm]")
        return im.astype(np.float32) / 1000.0

    def masks(self, view: int, frame: int) -> np.ndarray | None:
        """(H, W) int64 camera-local mask ids (0 = background), or None where missing.

        Colour masks get ids from their colours (the colour's 24-bit value), so one colour
        keeps one id in every frame of the camera.
        """
        path = self._file("masks", self.cameras.names[view], frame)
        if path is None:
            return None
        im = read_png(path, self._size)
        if im.ndim == 2:
            return im.astype(np.int64)
        rgb = cv2.cvtColor(im[..., :3], cv2.COLOR_BGR2RGB).astype(np.int64)
        return (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]


def simulate_raw_scene(scene_dir: str | os.PathLike, out_dir: str | os.PathLike, seed: int = 0,
                       tracks_per_camera: int = 3000, track_noise_px: float = 0.5, track_drift_px: float = 0.05,
                       track_outliers: float = 0.02, colour_masks: tuple[int, ...] = (0,)) -> Path:
    """A raw scene from a simulated one (``warpgs.data.generate``), as the front ends would give it.

    rgb/ and depth/ are copied; masks/ get a random relabelling per camera (ids 1..255 in no
    order; the cameras in ``colour_masks`` as colour PNGs); tracks/ follow true surface points
    (from gt/) through every frame with pixel noise, a random-walk drift, a fraction of
    outliers, and visibility from the depth maps (occluded or off-screen = not visible).
    The output is written to a temporary folder and renamed when complete.
    """
    scene = Scene(scene_dir)
    gt = scene.ground_truth()
    if gt is None:
        raise ValueError(f"{scene_dir}: not a simulated scene (no gt/poses.npz)")
    rng = np.random.default_rng(seed)
    out = Path(out_dir)
    tmp = out.with_name(out.name + f".tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    cams, m, total = scene.cameras, scene.num_objects, scene.num_frames
    poses = gt["poses"]
    labels = [scene.labels(f).numpy() for f in range(total)]
    depths = [scene.depth(f).numpy() for f in range(total)]
    palette = rng.integers(32, 256, size=(len(cams), m, 3))
    for v, cam in enumerate(cams.names):
        ids = rng.permutation(np.arange(1, 256))[:m]
        for f in range(total):
            name = scene.rgb_files[v][f].name
            (tmp / "rgb" / cam).mkdir(parents=True, exist_ok=True)
            shutil.copyfile(scene.rgb_files[v][f], tmp / "rgb" / cam / name)
            (tmp / "depth" / cam).mkdir(parents=True, exist_ok=True)
            shutil.copyfile(scene.files.image("depth", cam, scene.video_frame(f)), tmp / "depth" / cam / name)
            lab = labels[f][v]
            if v in colour_masks:
                mask = np.zeros((*lab.shape, 3), np.uint8)
                mask[lab > 0] = palette[v][lab[lab > 0] - 1]
                mask = cv2.cvtColor(mask, cv2.COLOR_RGB2BGR)
            else:
                mask = np.where(lab > 0, ids[np.maximum(lab, 1) - 1], 0).astype(np.uint8)
            write_png(tmp / "masks" / cam / name, mask)
        xy, visible = _simulate_tracks(cams[v], labels, depths, poses, v, tracks_per_camera, rng,
                                       track_noise_px, track_drift_px, track_outliers)
        (tmp / "tracks").mkdir(parents=True, exist_ok=True)
        with atomic_write(tmp / "tracks" / f"{cam}.npz") as t:
            np.savez(t, xy=xy.astype(np.float32), visible=visible)
    shutil.copyfile(scene.files.camera_meta, tmp / "camera_meta.json")
    shutil.rmtree(out, ignore_errors=True)
    os.replace(tmp, out)
    return out


def _simulate_tracks(cam: Cameras, labels, depths, poses, view: int, count: int, rng, noise: float, drift: float,
                     outliers: float) -> tuple[np.ndarray, np.ndarray]:
    """Tracks of surface points seen at frame 0 through every frame, with the front end's errors."""
    total = len(labels)
    lab0, d0 = labels[0][view], depths[0][view]
    ys, xs = np.nonzero((lab0 > 0) & (d0 > 0))
    pick = rng.choice(len(ys), size=min(count, len(ys)), replace=False)
    ys, xs = ys[pick], xs[pick]
    px = np.stack([xs + 0.5, ys + 0.5], 1)
    obj = lab0[ys, xs] - 1
    world0 = cam.unproject(torch.from_numpy(px)[None], torch.from_numpy(d0[ys, xs].astype(np.float64))[None])[0].numpy()
    inv0 = np.linalg.inv(poses[0])[obj]  # (P, 4, 4) object-from-world at frame 0
    body = np.einsum("pij,pj->pi", inv0[:, :3, :3], world0) + inv0[:, :3, 3]
    xy = np.zeros((len(px), total, 2))
    visible = np.zeros((len(px), total), bool)
    walk = np.zeros((len(px), 2))
    h, w = lab0.shape
    for f in range(total):
        P = poses[f][obj]
        world = np.einsum("pij,pj->pi", P[:, :3, :3], body) + P[:, :3, 3]
        uv, zc = cam.project(torch.from_numpy(world))
        uv, zc = uv[0].numpy(), zc[0].numpy()
        walk += rng.normal(0, drift, walk.shape)
        xy[:, f] = uv + walk + rng.normal(0, noise, uv.shape)
        wild = rng.random(len(px)) < outliers
        xy[wild, f] += rng.uniform(-20, 20, (int(wild.sum()), 2))
        inside = np.isfinite(uv).all(1) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        col = np.clip(np.nan_to_num(uv[:, 0]), 0, w - 1).astype(int)
        row = np.clip(np.nan_to_num(uv[:, 1]), 0, h - 1).astype(int)
        seen = depths[f][view][row, col]
        visible[:, f] = inside & (labels[f][view][row, col] == obj + 1) & (np.abs(seen - zc) < 0.01)
    return xy, visible
