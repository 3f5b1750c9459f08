"""The scene layout: where each file of a scene folder lies, what it holds, and its writer.

```
<root>/<scenario>/<split>/scene_XXXXX/
  camera_meta.json                 calibration (warpgs.Cameras.to_json / from_json)
  rgb/<cam_id>/{v:05d}.png         foreground-masked RGB, video frames v = first .. last + 3
  seg/<cam_id>/{v:05d}.png         object masks, object m in colour SEG_PALETTE[m - 1] (written), any colours of
                                   obj_id_to_color or single-channel labels (read)
  depth/<cam_id>/{v:05d}.png       optional: uint16 camera depth [mm], 0 = background
  obj_poses/<cam_id>/obj_poses.npz obj_poses, obj_poses_error: pickled dicts colour key -> {video frame: 4x4 / error}
  gs/<v>/params_coarse.npz         Gaussians of video frame v = first .. last (warpgs.Gaussians.save / load)
  gs/<v>/gs_soft_ids_coarse.npz    gaussian_ids_to_object_ids: Gamma (N, C, M); obj_id_to_color: pickled dict
                                   camera -> [(object id 1..M, [r, g, b]), ...]
  gt/                              optional, simulated scenes: poses.npz, sim_params.json, meshes/
```
Files are named by **video frame index**, not from 0; rgb/ and seg/ hold ``EXTRA_IMAGE_FRAMES``
frames more than gs/, appended at the end. An obj_poses key is an object's seg colour, each
channel as ``str(c / 255)``, joined by '_' (:func:`colour_key`).

:class:`SceneFiles` names the paths of one scene folder; :class:`warpgs.data.scene.Scene` reads
through it, and the simulator (``warpgs.data.generate``) and ``warpgs.prepare`` write
through its ``write_*`` methods, so both write the same files the same way.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..core.cameras import Cameras
from ..core.gaussians import Gaussians
from ..formats.imagefile import write_png

__all__ = ["SceneFiles", "SEG_PALETTE", "EXTRA_IMAGE_FRAMES", "IMAGE_KINDS", "GT_REQUIRED_KEYS", "colour_key",
           "GAMMA_KEY", "COLOUR_TABLE_KEY", "POSES_KEY", "POSE_ERRORS_KEY"]

EXTRA_IMAGE_FRAMES = 3  # rgb/ and seg/ frames beyond the last gs/ frame
IMAGE_KINDS = ("rgb", "seg", "depth")  # the per-camera image folders
# Keys of gs_soft_ids_coarse.npz and obj_poses.npz.
GAMMA_KEY = "gaussian_ids_to_object_ids"
COLOUR_TABLE_KEY = "obj_id_to_color"
POSES_KEY = "obj_poses"
POSE_ERRORS_KEY = "obj_poses_error"
# gt/poses.npz keys every reader needs (a generator may add more: velocities, masses, ...).
GT_REQUIRED_KEYS = ("poses", "kinds", "extents")

# Seg colours the writers give objects 1..M (distinct, as the paper's colour-coded masks).
SEG_PALETTE = np.array([[255, 0, 255], [0, 255, 255], [255, 0, 128], [0, 255, 0], [0, 0, 255], [255, 255, 0],
                        [255, 128, 0], [128, 0, 255], [0, 128, 255], [255, 0, 0], [128, 255, 0]], dtype=np.uint8)


def colour_key(rgb) -> str:
    """The obj_poses key of a seg colour: each channel as str(c / 255), joined by '_'."""
    return "_".join(str(int(c) / 255) for c in rgb)


@dataclass(frozen=True)
class SceneFiles:
    """The files of one scene folder ``root``, by video frame index, and the writer of each.

    The ``write_*`` methods make the folders they write into; a writer writes a whole scene into
    a temporary folder and renames it when complete.
    """

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    # -- paths ----------------------------------------------------------------------------
    @property
    def camera_meta(self) -> Path:
        return self.root / "camera_meta.json"

    def image(self, kind: str, camera: str, video_frame: int) -> Path:
        """``<kind>/<camera>/<video frame:05d>.png``, kind one of ``IMAGE_KINDS``."""
        return self.root / kind / camera / f"{video_frame:05d}.png"

    def image_frames(self, kind: str, camera: str) -> set[int]:
        """The video frames ``<kind>/<camera>/`` holds a PNG of."""
        return {int(p.stem) for p in (self.root / kind / camera).glob("*.png") if p.stem.isdigit()}

    def gs_folder(self, video_frame: int) -> Path:
        return self.root / "gs" / str(video_frame)

    def gs_frames(self) -> list[int]:
        """The video frames with a gs/ folder, ascending (other entries of gs/, the release's markers, are not)."""
        return sorted(int(p.name) for p in (self.root / "gs").glob("*") if p.is_dir() and p.name.isdigit())

    def gaussians(self, video_frame: int) -> Path:
        return self.gs_folder(video_frame) / "params_coarse.npz"

    def object_ids(self, video_frame: int) -> Path:
        return self.gs_folder(video_frame) / "gs_soft_ids_coarse.npz"

    def object_poses(self, camera: str) -> Path:
        return self.root / "obj_poses" / camera / "obj_poses.npz"

    @property
    def gt_poses(self) -> Path:
        return self.root / "gt" / "poses.npz"

    @property
    def sim_params(self) -> Path:
        """gt/sim_params.json, the last file a simulated scene's writer writes."""
        return self.root / "gt" / "sim_params.json"

    @property
    def meshes(self) -> Path:
        """gt/meshes/, one .obj an object."""
        return self.root / "gt" / "meshes"

    def mesh(self, index: int) -> Path:
        """The gt/meshes/ file of object index ``index`` (0..M-1), named with its seg colour."""
        return self.meshes / f"obj_{index:02d}_{'_'.join(map(str, SEG_PALETTE[index]))}.obj"

    # -- writers --------------------------------------------------------------------------
    def write_cameras(self, cameras: Cameras) -> None:
        cameras.to_json(self.camera_meta)

    def write_images(self, camera: str, video_frame: int, rgb: np.ndarray, labels: np.ndarray,
                     depth: np.ndarray) -> None:
        """rgb/, seg/ and depth/ of one camera at one video frame.

        rgb: (H, W, 3) uint8 RGB, written black where ``labels`` is 0 (foreground-masked).
        labels: (H, W) int object labels 0..M, written as seg colours SEG_PALETTE[label - 1].
        depth: (H, W) float camera depth [m], written as uint16 millimetres, 0 on the background.
        """
        foreground = labels > 0
        write_png(self.image("rgb", camera, video_frame),
                  cv2.cvtColor(rgb * foreground[..., None].astype(np.uint8), cv2.COLOR_RGB2BGR))
        seg = np.zeros((*labels.shape, 3), np.uint8)
        seg[foreground] = SEG_PALETTE[labels[foreground] - 1]
        write_png(self.image("seg", camera, video_frame), cv2.cvtColor(seg, cv2.COLOR_RGB2BGR))
        write_png(self.image("depth", camera, video_frame),
                  np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16) * foreground)

    def write_gaussians(self, video_frame: int, gaussians: Gaussians, gamma: np.ndarray,
                        cameras: Sequence[str]) -> None:
        """gs/<video frame>/: the Gaussians (their object ids are not written: Gamma holds them) and
        Gamma (N, C, M) of the C ``cameras``, with obj_id_to_color giving object m the colour
        SEG_PALETTE[m - 1] in every camera."""
        table = {name: [(i + 1, [int(x) for x in SEG_PALETTE[i]]) for i in range(gamma.shape[2])] for name in cameras}
        self.gs_folder(video_frame).mkdir(parents=True, exist_ok=True)
        gaussians.to("cpu").replace(object_ids=None).save(self.gaussians(video_frame))
        np.savez(self.object_ids(video_frame), **{GAMMA_KEY: gamma, COLOUR_TABLE_KEY: np.array(table, dtype=object)})

    def copy_gaussians(self, video_frame: int, source_frame: int) -> None:
        """gs/<video frame>/ as a copy of gs/<source frame>/ (a frame no camera saw)."""
        self.gs_folder(video_frame).mkdir(parents=True, exist_ok=True)
        for path in (self.gaussians, self.object_ids):
            shutil.copyfile(path(source_frame), path(video_frame))

    def write_object_poses(self, camera: str, poses: dict[int, dict], errors: dict[int, dict]) -> None:
        """obj_poses/<camera>/obj_poses.npz from, per object index m (0..M-1), a dict video frame ->
        4x4 world-from-object pose estimate and one video frame -> its error; keyed by the colour
        key of SEG_PALETTE[m]. Frames the camera did not see an object at are left out."""
        path = self.object_poses(camera)
        path.parent.mkdir(parents=True, exist_ok=True)
        keyed = [np.array({colour_key(SEG_PALETTE[m]): per_frame for m, per_frame in table.items()}, dtype=object)
                 for table in (poses, errors)]
        np.savez(path, **{POSES_KEY: keyed[0], POSE_ERRORS_KEY: keyed[1]})

    def write_ground_truth(self, arrays: dict, meshes: list, params: dict) -> None:
        """gt/ of a simulated scene: ``meshes`` (trimesh, object index order), poses.npz of ``arrays``
        (``GT_REQUIRED_KEYS`` at least: poses (F, M, 4, 4) by frame offset, kinds, extents) and,
        last, sim_params.json of ``params``."""
        missing = [key for key in GT_REQUIRED_KEYS if key not in arrays]
        if missing:
            raise ValueError(f"arrays: missing ground-truth keys {missing}")
        self.meshes.mkdir(parents=True, exist_ok=True)
        for i, mesh in enumerate(meshes):
            mesh.export(self.mesh(i))
        np.savez(self.gt_poses, **arrays)
        self.sim_params.write_text(json.dumps(params, indent=1))
