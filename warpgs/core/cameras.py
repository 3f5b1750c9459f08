"""Calibrated pinhole cameras (OpenCV convention) and camera rigs.

``K`` (C, 3, 3) intrinsics and ``w2c`` (C, 4, 4) world-to-camera extrinsics;
camera +X right, +Y down, +Z forward; all cameras share one image size.
The JSON form is the paper's ``camera_meta.json``:
``{"h": H, "w": W, "cam_id": [...], "k": [[3x3]...], "w2c": [[4x4]...]}``.
"""

from __future__ import annotations

import json
import math
import os
from importlib import resources
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ..utils.atomic import atomic_write
from ..utils.checks import as_tensor, check_int

__all__ = ["Cameras"]


class Cameras:
    """C pinhole cameras of one image size.

    Args:
        K: intrinsics [px], (C, 3, 3), ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (no skew).
        w2c: world-to-camera rigid transforms [m], (C, 4, 4).
        width, height: image size [px].
        names: one id per camera (the paper's ``cam_id``); defaults to cam0, cam1, ...
    """

    def __init__(self, K, w2c, width: int, height: int, names: Sequence[str] | None = None):
        self.K = as_tensor("K", K)
        self.w2c = as_tensor("w2c", w2c)
        self.width, self.height = check_int("width", width), check_int("height", height)
        c = self.K.shape[0] if self.K.ndim == 3 else -1
        self.names = [f"cam{i}" for i in range(max(c, 0))] if names is None else [str(n) for n in names]
        self._validate()
        self._derived: dict = {}

    def _validate(self) -> None:
        K, w2c = self.K, self.w2c
        if K.dtype not in (torch.float32, torch.float64):
            raise TypeError(f"K: expected float32 or float64, got {K.dtype}")
        if w2c.dtype != K.dtype:
            raise TypeError(f"w2c: expected dtype {K.dtype} (the dtype of K), got {w2c.dtype}")
        if w2c.device != K.device:
            raise ValueError(f"w2c: on device {w2c.device}, expected {K.device} (the device of K)")
        if K.ndim != 3 or K.shape[1:] != (3, 3) or K.shape[0] < 1:
            raise ValueError(f"K: expected shape (C, 3, 3) with C >= 1, got {tuple(K.shape)}")
        c = K.shape[0]
        if tuple(w2c.shape) != (c, 4, 4):
            raise ValueError(f"w2c: expected shape ({c}, 4, 4) to match K, got {tuple(w2c.shape)}")
        if len(self.names) != c:
            raise ValueError(f"names: expected {c} camera ids, got {len(self.names)}")
        if not bool(torch.isfinite(K).all()) or not bool(torch.isfinite(w2c).all()):
            raise ValueError("K/w2c: contain NaN or Inf")
        Kc = K.detach().cpu().double()
        if bool((Kc[:, 0, 0] <= 0).any()) or bool((Kc[:, 1, 1] <= 0).any()):
            raise ValueError("K: focal lengths fx = K[:, 0, 0] and fy = K[:, 1, 1] must be positive")
        zero = Kc[:, [0, 1, 2, 2], [1, 0, 0, 1]]
        if bool((zero.abs() > 1e-9).any()) or bool(((Kc[:, 2, 2] - 1).abs() > 1e-9).any()):
            raise ValueError("K: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (skew is not supported)")
        Wc = w2c.detach().cpu().double()
        bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)
        if not torch.allclose(Wc[:, 3, :], bottom.expand(c, 4), atol=1e-6):
            raise ValueError("w2c: the last row of every matrix must be [0, 0, 0, 1]")
        R = Wc[:, :3, :3]
        eye = torch.eye(3, dtype=torch.float64).expand(c, 3, 3)
        if not torch.allclose(R @ R.transpose(1, 2), eye, atol=1e-4) or bool((torch.linalg.det(R) < 0).any()):
            raise ValueError("w2c: the upper-left 3x3 block must be a rotation (orthonormal, det +1)")

    # -- basics ------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.K.shape[0]

    def __repr__(self) -> str:
        return f"Cameras(C={len(self)}, {self.width}x{self.height}, names={self.names}, device={self.device})"

    def __getitem__(self, idx) -> "Cameras":
        sel = torch.arange(len(self))[idx].reshape(-1)
        return Cameras(self.K[sel.to(self.device)], self.w2c[sel.to(self.device)], self.width, self.height,
                       [self.names[i] for i in sel.tolist()])

    def derived(self, key: str, build):
        """``build(self)``, computed on the first call per ``key`` and kept: for values a caller
        derives from ``K`` and ``w2c`` on every use (the renderer's kernel arguments). Assigning
        ``K`` or ``w2c`` clears them; writing into those tensors in place is not seen (cameras are
        values: build new ones to change them)."""
        if key not in self._derived:
            self._derived[key] = build(self)
        return self._derived[key]

    def __setattr__(self, name: str, value) -> None:
        if name in ("K", "w2c") and "_derived" in self.__dict__:
            self._derived.clear()  # derived from the old matrices
        super().__setattr__(name, value)

    def __getstate__(self) -> dict:
        # Derived values may hold device pointers: pickles and copies build their own.
        return {**self.__dict__, "_derived": {}}

    @property
    def num_cameras(self) -> int:
        return len(self)

    @property
    def device(self) -> torch.device:
        return self.K.device

    @property
    def dtype(self) -> torch.dtype:
        return self.K.dtype

    def to(self, device=None, dtype: torch.dtype | None = None) -> "Cameras":
        return Cameras(self.K.to(device=device, dtype=dtype), self.w2c.to(device=device, dtype=dtype),
                       self.width, self.height, self.names)

    @classmethod
    def cat(cls, cameras: Sequence["Cameras"]) -> "Cameras":
        """Concatenate camera sets of one image size."""
        cameras = list(cameras)
        if not cameras:
            raise ValueError("cameras: expected at least one Cameras")
        w, h = cameras[0].width, cameras[0].height
        for i, c in enumerate(cameras):
            if (c.width, c.height) != (w, h):
                raise ValueError(f"cameras[{i}]: image size {c.width}x{c.height} differs from {w}x{h}")
        return cls(torch.cat([c.K for c in cameras]), torch.cat([c.w2c for c in cameras]), w, h,
                   [n for c in cameras for n in c.names])

    # -- geometry ----------------------------------------------------------------------
    @property
    def c2w(self) -> torch.Tensor:
        """Camera-to-world transforms, (C, 4, 4)."""
        out = torch.zeros_like(self.w2c)
        out[:, :3, :3] = self.w2c[:, :3, :3].transpose(1, 2)
        out[:, :3, 3] = self.centers
        out[:, 3, 3] = 1
        return out

    @property
    def centers(self) -> torch.Tensor:
        """Camera centres in world coordinates [m], (C, 3): -R^T t."""
        return -torch.einsum("cji,cj->ci", self.w2c[:, :3, :3], self.w2c[:, :3, 3])

    def world_to_camera(self, points: torch.Tensor) -> torch.Tensor:
        """World points (N, 3) -> camera-frame points (C, N, 3)."""
        points = _check_points(points, self)
        return points @ self.w2c[:, :3, :3].transpose(1, 2) + self.w2c[:, None, :3, 3]

    def project(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World points (N, 3) -> pixel coordinates (C, N, 2) and camera depth z [m] (C, N).

        Pixel centres are at integer + 0.5 coordinates of the OpenCV convention
        (pixel (0, 0) covers [0, 1) x [0, 1)). Points at or behind the camera
        get NaN pixels.
        """
        pc = self.world_to_camera(points)
        z = pc[..., 2]
        safe = torch.where(z > 0, z, torch.full_like(z, float("nan")))
        fx, fy = self.K[:, None, 0, 0], self.K[:, None, 1, 1]
        cx, cy = self.K[:, None, 0, 2], self.K[:, None, 1, 2]
        uv = torch.stack([fx * pc[..., 0] / safe + cx, fy * pc[..., 1] / safe + cy], dim=-1)
        return uv, z

    def unproject(self, uv: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Pixel coordinates (C, N, 2) at camera depth z [m] (C, N) -> world points (C, N, 3).

        The inverse of :meth:`project` (same pixel convention), computed in the precision of
        ``uv`` where that is finer than the cameras' (e.g. float64 depth lifting).
        """
        uv, z = as_tensor("uv", uv), as_tensor("z", z)
        c = len(self)
        if uv.ndim != 3 or uv.shape[0] != c or uv.shape[2] != 2:
            raise ValueError(f"uv: expected shape ({c}, N, 2), got {tuple(uv.shape)}")
        if tuple(z.shape) != tuple(uv.shape[:2]):
            raise ValueError(f"z: expected shape {tuple(uv.shape[:2])}, got {tuple(z.shape)}")
        dt = torch.promote_types(uv.dtype, self.dtype)
        K, w2c, uv, z = self.K.to(dt), self.w2c.to(dt), uv.to(dt), z.to(dt)
        local = torch.stack([(uv[..., 0] - K[:, None, 0, 2]) / K[:, None, 0, 0] * z,
                             (uv[..., 1] - K[:, None, 1, 2]) / K[:, None, 1, 1] * z, z], dim=-1)
        # local = R world + t, so world = R^T (local - t).
        return (local - w2c[:, None, :3, 3]) @ w2c[:, :3, :3]

    def transformed(self, transform: torch.Tensor) -> "Cameras":
        """The same cameras after the world is moved by the rigid ``transform`` (4, 4).

        If scene points move as p' = T p, the new world-to-camera is w2c T^-1,
        so every point projects to the same pixel as before.
        """
        T = as_tensor("transform", transform).to(self.w2c)
        if tuple(T.shape) != (4, 4):
            raise ValueError(f"transform: expected shape (4, 4), got {tuple(T.shape)}")
        return Cameras(self.K, self.w2c @ torch.linalg.inv(T), self.width, self.height, self.names)

    # -- builders ----------------------------------------------------------------------
    @classmethod
    def look_at(cls, eyes, targets, width: int, height: int, fov_x_deg: float = 84.0,
                up=(0.0, 0.0, 1.0), names: Sequence[str] | None = None) -> "Cameras":
        """Cameras at ``eyes`` (C, 3) looking at ``targets`` (C, 3) or (3,), world ``up`` (Z by default).

        ``fov_x_deg`` is the horizontal field of view; pixels are square and the
        principal point is the image centre.
        """
        eyes = torch.as_tensor(np.asarray(eyes, dtype=np.float64)).reshape(-1, 3)
        targets = torch.as_tensor(np.asarray(targets, dtype=np.float64)).reshape(-1, 3).expand_as(eyes)
        up = torch.as_tensor(np.asarray(up, dtype=np.float64)).reshape(3)
        if not 0.0 < fov_x_deg < 180.0:
            raise ValueError(f"fov_x_deg: expected a field of view in (0, 180), got {fov_x_deg}")
        forward = targets - eyes
        if bool((forward.norm(dim=1) < 1e-9).any()):
            raise ValueError("eyes/targets: a camera's eye coincides with its target")
        forward = forward / forward.norm(dim=1, keepdim=True)
        right = torch.linalg.cross(forward, up.expand_as(forward))
        if bool((right.norm(dim=1) < 1e-6).any()):
            raise ValueError("up: a camera looks along the up direction; choose another up vector")
        right = right / right.norm(dim=1, keepdim=True)
        down = torch.linalg.cross(forward, right)
        R = torch.stack([right, down, forward], dim=1)
        w2c = torch.zeros(len(eyes), 4, 4, dtype=torch.float64)
        w2c[:, :3, :3] = R
        w2c[:, :3, 3] = -(R @ eyes[:, :, None])[:, :, 0]
        w2c[:, 3, 3] = 1
        f = 0.5 * width / math.tan(math.radians(fov_x_deg) / 2)
        K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=torch.float64)
        return cls(K.expand(len(eyes), 3, 3).clone().float(), w2c.float(), width, height, names)

    @classmethod
    def ring(cls, num_cameras: int = 4, radius: float = 0.9, elevation: float = 0.55,
             target=(0.0, 0.0, 0.05), width: int = 640, height: int = 480, fov_x_deg: float = 84.0,
             start_angle_deg: float = 45.0) -> "Cameras":
        """``num_cameras`` cameras evenly spaced on a circle around a table, looking at ``target``.

        ``radius`` [m] is the horizontal distance from the target, ``elevation`` [m]
        the height above the table (z = 0).
        """
        if num_cameras < 1:
            raise ValueError(f"num_cameras: expected >= 1, got {num_cameras}")
        if radius <= 0:
            raise ValueError(f"radius: expected > 0, got {radius}")
        angles = np.radians(start_angle_deg) + 2 * np.pi * np.arange(num_cameras) / num_cameras
        tx, ty, _ = target
        eyes = np.stack([tx + radius * np.cos(angles), ty + radius * np.sin(angles),
                         np.full(num_cameras, elevation)], axis=1)
        return cls.look_at(eyes, target, width, height, fov_x_deg)

    @classmethod
    def from_rig(cls, name: str = "table4", **overrides) -> "Cameras":
        """A rig shipped in ``assets/rigs/<name>.json`` (arguments of :meth:`ring`), with overrides."""
        return cls.ring(**{**cls.rig_parameters(name), **overrides})

    @staticmethod
    def rig_parameters(name: str) -> dict:
        """The :meth:`ring` arguments of the rig shipped in ``assets/rigs/<name>.json``."""
        rigs = resources.files("warpgs.assets") / "rigs"
        path = rigs / f"{name}.json"
        if not path.is_file():
            known = sorted(p.name[:-5] for p in rigs.iterdir() if p.name.endswith(".json"))
            raise ValueError(f"name: unknown camera rig {name!r}, shipped rigs are {known}")
        return json.loads(path.read_text())

    # -- camera_meta.json ----------------------------------------------------------------
    @classmethod
    def from_json(cls, path: str | os.PathLike) -> "Cameras":
        """Read the paper's ``camera_meta.json``."""
        path = Path(path)
        try:
            meta = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"{path}: not a readable JSON file ({e})") from e
        if not isinstance(meta, dict):
            raise ValueError(f"{path}: expected a JSON object with keys h, w, cam_id, k, w2c")
        missing = [k for k in ("h", "w", "k", "w2c") if k not in meta]
        if missing:
            raise ValueError(f"{path}: missing keys {missing}")
        try:
            K = np.asarray(meta["k"], dtype=np.float64)
            w2c = np.asarray(meta["w2c"], dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{path}: k / w2c are not numeric arrays ({e})") from e
        if K.shape == (3, 3):
            K = np.broadcast_to(K, (w2c.shape[0] if w2c.ndim == 3 else 1, 3, 3))
        names = meta.get("cam_id")
        try:
            return cls(torch.from_numpy(np.array(K, dtype=np.float32)), torch.from_numpy(w2c.astype(np.float32)),
                       meta["w"], meta["h"], names)
        except (ValueError, TypeError) as e:
            raise ValueError(f"{path}: {e}") from e

    def to_json(self, path: str | os.PathLike) -> None:
        """Write the paper's ``camera_meta.json``, atomically."""
        meta = {"h": self.height, "w": self.width, "cam_id": list(self.names),
                "k": self.K.detach().cpu().double().tolist(), "w2c": self.w2c.detach().cpu().double().tolist()}
        with atomic_write(path) as tmp:
            tmp.write_text(json.dumps(meta))




def _check_points(points, cams: Cameras) -> torch.Tensor:
    points = as_tensor("points", points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected shape (N, 3), got {tuple(points.shape)}")
    if points.device != cams.device:
        raise ValueError(f"points: on device {points.device}, expected {cams.device} (the cameras' device)")
    return points.to(cams.dtype)
