"""From multi-view video to training data: ``python -m warpgs.prepare RAW_SCENE --out SCENE``.

The paper's pre-processing (Sec. 4.2 and supplementary "Data Pre-processing") on the
outputs of the learned front ends (a raw scene, see :mod:`warpgs.data.raw`):

1. Mask association: every camera's masks are lifted to 3D with depth; per camera and
   mask id, the 3D centroid of every frame. Cameras are matched one by one (most masks
   first) to the objects found so far by Hungarian matching on the mean centroid distance
   over the frames both see, giving ids consistent across cameras and time.
2. Per-frame Gaussian Splatting with :func:`warpgs.render`: Gaussians start at the
   depth-lifted foreground pixels (their colour, a pixel-footprint size) and Adam fits
   every parameter to the foreground-masked images (L1) and the masks (alpha L1); nearly
   transparent Gaussians are pruned, Gaussians seen by fewer than 3 cameras or rendering
   mostly onto background pixels (floaters) are dropped.
3. Object ids per Gaussian from rendering contributions (:func:`warpgs.rendering_contributions`),
   stored as the layout's Gamma scores.
4. Object poses: :func:`warpgs.ops.fit_rigid` (robust, outliers trimmed) on 3D-lifted point
   tracks of every camera from frame 0 to each frame, so poses do not drift; where too few
   tracks reach back, frame-to-frame fits are chained and ICP (open3d) against the object's
   frame-0 point cloud fused from every camera refines them. Each camera's residual against
   that cloud is its pose error; the scene reader takes the lowest-error camera per frame and
   moves the reference frame's Gaussians by it.

The output is the scene layout, written through ``warpgs.data.layout``, plus ``depth/`` and
``prepare_report.json`` (timings, PSNR per view, warnings). It is written to a temporary
folder and renamed when complete.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from tqdm import tqdm

from ..core import ops
from ..core.cameras import Cameras
from ..core.gaussians import Gaussians
from ..core.metrics import psnr
from ..core.raster import render, rendering_contributions
from ..data.layout import EXTRA_IMAGE_FRAMES, SEG_PALETTE, SceneFiles
from ..data.raw import RawScene
from ..utils.checks import check_int
from ..utils.conventions import SH_C0
from ..utils.distributed import resolve_device

__all__ = ["PrepareConfig", "prepare_scene", "associate_masks"]


@dataclass(kw_only=True)
class PrepareConfig:
    """Settings of :func:`prepare_scene`.

    Attributes:
        max_gaussians: Gaussians a frame starts from (lifted pixels, subsampled evenly).
        iterations: Adam steps of each frame's Gaussian Splatting fit.
        min_views: a Gaussian must contribute to at least this many cameras (or all, if fewer).
        min_mask_fraction: masks smaller than this fraction of the image are ignored.
        association_radius: [m] mask centroids farther apart than this never match.
        icp_distance: [m] ICP correspondence distance (halved in a second, finer pass).
        min_track_points: correspondences a track fit needs; with fewer from frame 0 the frame-to-frame
            fit is chained and refined by ICP (with fewer of those too, ICP starts from the last pose).
        device: "auto" (CUDA when available), "cpu" or "cuda[:i]" for the splatting fits.
    """

    max_gaussians: int = 6000
    iterations: int = 60
    min_views: int = 3
    min_mask_fraction: float = 30 / (640 * 480)
    association_radius: float = 0.15
    icp_distance: float = 0.01
    min_track_points: int = 20
    device: str = "auto"

    def __post_init__(self) -> None:
        for name, low in (("max_gaussians", 1), ("iterations", 0), ("min_views", 1), ("min_track_points", 3)):
            setattr(self, name, check_int(name, getattr(self, name), low))
        for name in ("min_mask_fraction", "association_radius", "icp_distance"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a number > 0, got {v!r}")
        if not (self.device in ("auto", "cpu") or str(self.device).startswith("cuda")):
            raise ValueError(f"device: expected 'auto', 'cpu' or 'cuda[:i]', got {self.device!r}")


@dataclass
class _Report:
    timings: dict = field(default_factory=dict)
    psnr: dict = field(default_factory=dict)
    gaussians: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)


def _warn(report: _Report, message: str) -> None:
    report.warnings.append(message)
    warnings.warn(message, stacklevel=3)


def _lift(cam: Cameras, depth: np.ndarray, xs: np.ndarray, ys: np.ndarray, uv: np.ndarray | None = None) -> np.ndarray:
    """World points of pixels (xs, ys) at their depth (camera ``cam``, one camera).

    The rays go through the pixel centres, or through ``uv`` (P, 2) sub-pixel positions
    (OpenCV convention, e.g. tracks) with the depth of the pixel holding them.
    """
    uv = np.stack([xs + 0.5, ys + 0.5], 1) if uv is None else uv
    z = depth[ys, xs].astype(np.float64)
    return cam.unproject(torch.from_numpy(uv.astype(np.float64))[None], torch.from_numpy(z)[None])[0].numpy()


class _Frames:
    """The raw scene's frames, read once: rgb, depth, camera-local masks (None where missing)."""

    def __init__(self, raw: RawScene, report: _Report):
        c, t = len(raw.cameras), raw.num_frames
        self.rgb = [[raw.rgb(v, f) for v in range(c)] for f in range(t)]
        self.depth = [[raw.depth(v, f) for v in range(c)] for f in range(t)]
        self.masks = [[raw.masks(v, f) for v in range(c)] for f in range(t)]
        self.available = np.array([[self.rgb[f][v] is not None and self.depth[f][v] is not None
                                    and self.masks[f][v] is not None for v in range(c)] for f in range(t)])
        for f in range(t):
            missing = [raw.cameras.names[v] for v in range(c) if not self.available[f, v]]
            if missing:
                _warn(report, f"frame {f}: cameras {missing} lack rgb, depth or masks; left out there")


def associate_masks(cameras: Cameras, depths, masks, min_pixels: int, radius: float) -> tuple[list[dict], int]:
    """Camera-local mask ids -> global object ids 1..M, consistent across cameras.

    Args:
        depths, masks: per frame, per camera (H, W) arrays or None.
        min_pixels: masks with fewer valid pixels are ignored.
        radius: [m] largest mean centroid distance of a match.

    Returns:
        per camera a dict local id -> global id, and M.
    """
    c = len(cameras)
    tracks = []  # per camera: local id -> {frame: centroid}
    for v in range(c):
        per_id: dict[int, dict[int, np.ndarray]] = {}
        for f in range(len(masks)):
            mask, depth = masks[f][v], depths[f][v]
            if mask is None or depth is None:
                continue
            for local in np.unique(mask[mask > 0]):
                ys, xs = np.nonzero((mask == local) & (depth > 0))
                if len(ys) >= min_pixels:
                    per_id.setdefault(int(local), {})[f] = _lift(cameras[v], depth, xs, ys).mean(0)
        tracks.append(per_id)
    order = sorted(range(c), key=lambda v: -len(tracks[v]))
    objects: list[dict[int, list[np.ndarray]]] = []  # global object -> {frame: centroids from matched cameras}
    mapping = [dict() for _ in range(c)]
    for v in order:
        local_ids = sorted(tracks[v])
        cost = np.full((len(local_ids), max(len(objects), 1)), 1e6)
        for i, local in enumerate(local_ids):
            for j, obj in enumerate(objects):
                common = [f for f in tracks[v][local] if f in obj]
                if common:
                    cost[i, j] = np.mean([np.linalg.norm(tracks[v][local][f] - np.mean(obj[f], 0)) for f in common])
        rows, cols = linear_sum_assignment(cost) if objects else (np.array([], int), np.array([], int))
        matched = {int(r): int(col) for r, col in zip(rows, cols) if cost[r, col] <= radius}
        for i, local in enumerate(local_ids):
            j = matched.get(i)
            if j is None:
                objects.append({})
                j = len(objects) - 1
            for f, centroid in tracks[v][local].items():
                objects[j].setdefault(f, []).append(centroid)
            mapping[v][local] = j + 1
    return mapping, len(objects)


def _global_labels(masks, mapping) -> np.ndarray:
    lookup = np.zeros(int(max(masks.max(), max(mapping, default=0))) + 1, dtype=np.int64)
    for local, g in mapping.items():
        lookup[local] = g
    return lookup[masks]


def _initial_gaussians(frames: _Frames, cameras: Cameras, labels, frame: int, views, budget: int) -> Gaussians:
    """Gaussians at the depth-lifted foreground pixels of every view, ~``budget`` of them."""
    pixels = [np.nonzero((labels[v] > 0) & (frames.depth[frame][v] > 0)) for v in views]
    total = sum(len(ys) for ys, _ in pixels)
    stride = max(1, math.ceil(math.sqrt(total / budget)))  # every stride-th pixel along both axes
    means, colours, sizes = [], [], []
    for v, (ys, xs) in zip(views, pixels):
        keep = (ys % stride == 0) & (xs % stride == 0)
        ys, xs = ys[keep], xs[keep]
        means.append(_lift(cameras[v], frames.depth[frame][v], xs, ys))
        colours.append(frames.rgb[frame][v][ys, xs] / 255.0)
        # About the footprint of the stride x stride pixels the Gaussian stands for.
        sizes.append(frames.depth[frame][v][ys, xs] / float(cameras.K[v, 0, 0]) * stride * 0.6)
    means, colours, sizes = (np.concatenate(a) for a in (means, colours, sizes))
    if len(means) == 0:
        raise ValueError(f"frame {frame}: no foreground pixel with depth in any camera")
    n = len(means)
    sh = np.zeros((n, 16, 3))
    sh[:, 0] = (colours - 0.5) / SH_C0
    f32 = lambda a: torch.from_numpy(np.asarray(a, dtype=np.float32))  # noqa: E731
    return Gaussians(f32(means), f32(np.tile([1.0, 0, 0, 0], (n, 1))), f32(np.log(np.repeat(sizes[:, None], 3, 1))),
                     torch.full((n,), 2.0), f32(sh))


def _fit_frame(g: Gaussians, cams: Cameras, images: torch.Tensor, masks: torch.Tensor, iterations: int) -> Gaussians:
    """Adam on every Gaussian parameter against masked images (L1) and masks (alpha L1)."""
    params = {name: getattr(g, name).clone().requires_grad_() for name in
              ("means", "quats", "log_scales", "logit_opacities", "sh")}
    # Learning rates of 3DGS (positions for a ~1 m scene); SH beyond degree 0 learn 20x slower.
    opt = torch.optim.Adam([{"params": [params["means"]], "lr": 1.6e-4},
                            {"params": [params["quats"]], "lr": 1e-3},
                            {"params": [params["log_scales"]], "lr": 5e-3},
                            {"params": [params["logit_opacities"]], "lr": 5e-2},
                            {"params": [params["sh"]], "lr": 2.5e-3}])
    for it in range(iterations):
        out = render(Gaussians(**params), cams, sh_degree=0 if it < iterations // 3 else None)
        loss = (out.rgb - images).abs().mean() + 0.2 * (out.alpha - masks).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        params["sh"].grad[:, 1:] *= 0.05
        opt.step()
    return Gaussians(**{k: v.detach() for k, v in params.items()})


def _robust_fit(src: np.ndarray, dst: np.ndarray, device: torch.device) -> np.ndarray:
    """4x4 rigid motion src -> dst, refit twice without correspondences > 3 median residuals."""
    keep = np.ones(len(src), bool)
    T = np.eye(4)
    for _ in range(3):
        R, t = ops.fit_rigid(torch.from_numpy(src[keep]).to(device), torch.from_numpy(dst[keep]).to(device),
                             torch.zeros(int(keep.sum()), dtype=torch.int64, device=device), 1)
        T[:3, :3], T[:3, 3] = R[0].cpu().numpy(), t[0].cpu().numpy()
        residual = np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - dst, axis=1)
        keep = residual <= max(3 * np.median(residual[keep]), 0.003)
        if keep.sum() < 3:
            break
    return T


def _track_correspondences(raw: RawScene, frames: _Frames, labels, view: int, obj: int, fa: int, fb: int):
    """3D points of object ``obj`` at frames ``fa`` and ``fb`` from camera ``view``'s tracks (both (P, 3))."""
    none = (np.zeros((0, 3)), np.zeros((0, 3)))
    if raw.tracks[view] is None or not (frames.available[fa, view] and frames.available[fb, view]):
        return none
    xy, visible = raw.tracks[view]
    if max(fa, fb) >= xy.shape[1]:
        return none
    h, w = labels[fa][view].shape
    ok = visible[:, fa] & visible[:, fb]
    ua, ub = xy[ok, fa], xy[ok, fb]
    a, b = np.floor(ua).astype(int), np.floor(ub).astype(int)
    inside = (a >= 0).all(1) & (a[:, 0] < w) & (a[:, 1] < h) & (b >= 0).all(1) & (b[:, 0] < w) & (b[:, 1] < h)
    a, b, ua, ub = a[inside], b[inside], ua[inside], ub[inside]
    da, db = frames.depth[fa][view], frames.depth[fb][view]
    on = (labels[fa][view][a[:, 1], a[:, 0]] == obj) & (labels[fb][view][b[:, 1], b[:, 0]] == obj) & \
        (da[a[:, 1], a[:, 0]] > 0) & (db[b[:, 1], b[:, 0]] > 0)
    cam = raw.cameras[view]
    return _lift(cam, da, a[on, 0], a[on, 1], ua[on]), _lift(cam, db, b[on, 0], b[on, 1], ub[on])


def _track_fit(raw, frames, labels, obj: int, fa: int, fb: int, device: torch.device):
    """(motion fa -> fb from every camera's tracks, correspondence count)."""
    pairs = [_track_correspondences(raw, frames, labels, v, obj, fa, fb) for v in range(len(raw.cameras))]
    src, dst = np.concatenate([p[0] for p in pairs]), np.concatenate([p[1] for p in pairs])
    return (_robust_fit(src, dst, device) if len(src) >= 3 else np.eye(4)), len(src)


def _object_clouds(cameras: Cameras, frames: _Frames, labels, frame: int, obj: int, views, limit: int = 6000):
    """Depth-lifted points of object ``obj`` at ``frame`` from ``views`` (evenly thinned to ``limit``)."""
    pts = []
    for v in views:
        if not frames.available[frame, v]:
            continue
        ys, xs = np.nonzero((labels[frame][v] == obj) & (frames.depth[frame][v] > 0))
        if len(ys):
            pts.append(_lift(cameras[v], frames.depth[frame][v], xs, ys))
    if not pts:
        return np.zeros((0, 3))
    pts = np.concatenate(pts)
    return pts[np.linspace(0, len(pts) - 1, min(limit, len(pts))).astype(int)]


def _seeing(frames: _Frames, labels, frame: int, obj: int, min_pixels: int) -> list[int]:
    """The cameras whose ``frame`` shows >= ``min_pixels`` of object ``obj``."""
    return [v for v in range(len(labels[frame])) if frames.available[frame, v]
            and (labels[frame][v] == obj).sum() >= min_pixels]


def _rotation_angle(R: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def _estimate_poses(raw: RawScene, frames: _Frames, labels, m: int, cfg: PrepareConfig, min_pixels: int,
                    report: _Report, progress: bool):
    """Per camera {object index: {frame: 4x4}} poses and errors; object frames at their frame-0 centroids.

    Frame f's pose: one robust fit over every camera's track correspondences between frame 0
    and f. Where too few tracks reach back to frame 0, the fit from f-1 to f is chained on and
    point-to-point ICP of the cameras' points at f against the object's frame-0 cloud refines
    it. (With plenty of tracks ICP made poses worse on simulated scenes, 640x480 cubes: 1.15 cm
    / 5.5 degrees worst with it, 0.12 cm / 4.4 without.) Each camera that sees the object gets
    that pose with its own residual against the frame-0 cloud as error.
    """
    import open3d as o3d
    from scipy.spatial import cKDTree

    cams, total = raw.cameras, raw.num_frames
    c = len(cams)
    tables = [{o: {} for o in range(m)} for _ in range(c)]
    errors = [{o: {} for o in range(m)} for _ in range(c)]
    icp = o3d.pipelines.registration
    device = resolve_device(cfg.device)
    for o in tqdm(range(m), desc="object poses", disable=not progress):
        obj = o + 1
        seen0 = _seeing(frames, labels, 0, obj, min_pixels)
        if not seen0:
            _warn(report, f"object {obj}: not seen at frame 0; it keeps one pose throughout")
            continue
        model = _object_clouds(cams, frames, labels, 0, obj, seen0)
        tree = cKDTree(model)
        target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model))
        P0 = np.eye(4)
        P0[:3, 3] = model.mean(0)
        for v in seen0:
            tables[v][o][0], errors[v][o][0] = P0, 0.0
        rel = np.eye(4)  # frame 0 -> the latest frame with a pose
        lost = []
        for f in range(1, total):
            views = _seeing(frames, labels, f, obj, min_pixels)
            if not views:
                lost.append(f)
                continue
            # Long tracks from frame 0 fit frame f directly (no drift); where too few survive,
            # the step from the previous frame is chained on.
            direct, count = _track_fit(raw, frames, labels, obj, 0, f, device)
            if count >= cfg.min_track_points:
                estimate = direct
            else:
                step, steps = _track_fit(raw, frames, labels, obj, f - 1, f, device)
                estimate = (step if steps >= cfg.min_track_points else np.eye(4)) @ rel
                # Too few tracks reach back to frame 0: ICP against the frame-0 cloud refines the
                # chained estimate (kept where it converges near it: a symmetric object lets ICP slide).
                obs = _object_clouds(cams, frames, labels, f, obj, views)
                result = icp.registration_icp(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(obs)), target,
                                              cfg.icp_distance, np.linalg.inv(estimate),
                                              icp.TransformationEstimationPointToPoint(),
                                              icp.ICPConvergenceCriteria(max_iteration=50))
                refined = np.linalg.inv(np.asarray(result.transformation))
                change = refined @ np.linalg.inv(estimate)
                if (result.fitness >= 0.8 and np.linalg.norm(change[:3, 3]) <= 2 * cfg.icp_distance
                        and _rotation_angle(change[:3, :3]) <= 5.0):
                    estimate = refined
            rel = estimate
            back = np.linalg.inv(rel)
            for v in views:
                pts = _object_clouds(cams, frames, labels, f, obj, [v], limit=2000)
                residual, _ = tree.query(pts @ back[:3, :3].T + back[:3, 3])
                tables[v][o][f], errors[v][o][f] = rel @ P0, float(np.sqrt(np.mean(residual ** 2)))
        if lost:
            _warn(report, f"object {obj}: no camera sees it at frames {lost}; the nearest pose holds there")
    return tables, errors


def prepare_scene(raw_dir: str | os.PathLike, out_dir: str | os.PathLike, config: PrepareConfig | None = None,
                  progress: bool = True) -> dict:
    """Turn the raw scene ``raw_dir`` into the scene layout at ``out_dir``; returns the report dict."""
    cfg = config or PrepareConfig()
    device = resolve_device(cfg.device)
    report = _Report()
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        report.timings[name] = round(now - clock, 3)
        clock = now

    raw = RawScene(raw_dir)
    cams, total = raw.cameras, raw.num_frames
    if total <= EXTRA_IMAGE_FRAMES:
        raise ValueError(f"{raw_dir}: {total} frames; the scene layout needs at least {EXTRA_IMAGE_FRAMES + 1} "
                         f"(gs/ has {EXTRA_IMAGE_FRAMES} fewer)")
    c = len(cams)
    frames = _Frames(raw, report)
    min_pixels = max(5, int(round(cfg.min_mask_fraction * cams.width * cams.height)))
    lap("read")

    mapping, m = associate_masks(cams, frames.depth, frames.masks, min_pixels, cfg.association_radius)
    if m == 0:
        raise ValueError(f"{raw_dir}: no object mask with depth in any camera")
    if m > len(SEG_PALETTE):
        raise ValueError(f"{raw_dir}: {m} objects found, the seg palette has {len(SEG_PALETTE)} colours")
    empty = np.zeros((cams.height, cams.width), np.int64)
    # A camera missing a frame's rgb, depth or masks is written empty there (black rgb, no labels).
    labels = [[_global_labels(frames.masks[f][v], mapping[v]) if frames.available[f, v] else empty
               for v in range(c)] for f in range(total)]
    lap("associate masks")

    out = Path(out_dir)
    tmp = out.with_name(out.name + f".tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    files = SceneFiles(tmp)
    try:  # an interrupted or failed run leaves neither a partial scene nor its temporary folder
        for v, cam in enumerate(cams.names):
            for f in range(total):
                lab = labels[f][v]
                rgb = frames.rgb[f][v] if frames.rgb[f][v] is not None else np.zeros((*lab.shape, 3), np.uint8)
                depth = frames.depth[f][v] if frames.depth[f][v] is not None else np.zeros(lab.shape, np.float32)
                files.write_images(cam, raw.first_frame + f, rgb, lab, depth)
        files.write_cameras(cams)
        lap("write images")

        for f in tqdm(range(total - EXTRA_IMAGE_FRAMES), desc="Gaussian Splatting per frame", disable=not progress):
            views = [v for v in range(c) if frames.available[f, v] and (labels[f][v] > 0).any()]
            if not views:
                if f == 0:
                    raise ValueError(f"{raw_dir}: frame {f} has no camera with an object in view, nor an earlier frame")
                _warn(report, f"frame {f}: no camera sees an object; its Gaussians repeat frame {f - 1}'s")
                files.copy_gaussians(raw.first_frame + f, raw.first_frame + f - 1)
                continue
            sub = cams[views].to(device)
            images = torch.from_numpy(np.stack([frames.rgb[f][v] * (labels[f][v] > 0)[..., None] for v in views]))
            images = images.float().div(255.0).to(device)
            masks = torch.from_numpy(np.stack([labels[f][v] > 0 for v in views])).float().to(device)
            g = _initial_gaussians(frames, cams, labels[f], f, views, cfg.max_gaussians).to(device)
            g = _fit_frame(g, sub, images, masks, cfg.iterations)
            g = g.subset(torch.sigmoid(g.logit_opacities) > 0.02)
            # Gamma over the objects and, as label M + 1, the background of each view.
            lab = torch.from_numpy(np.stack([np.where(labels[f][v] > 0, labels[f][v], m + 1) for v in views]))
            lab = lab.to(device)
            gamma = rendering_contributions(g, sub, lab, m + 1)
            seen = (gamma.amax(2) > 1e-3).sum(1)
            floater = gamma[..., m].sum(1) > gamma[..., :m].amax(2).sum(1)
            keep = (seen >= min(cfg.min_views, len(views))) & ~floater
            g, gamma = g.subset(keep), gamma[keep, :, :m]
            with torch.no_grad():
                rendered = render(g, sub).rgb
            view_psnr = psnr(rendered, images).tolist()  # per view, one host read
            report.psnr[str(f)] = {cams.names[v]: round(p, 2) for v, p in zip(views, view_psnr)}
            report.gaussians[str(f)] = {"fitted": int(keep.numel()), "kept": int(keep.sum())}
            full = torch.zeros(len(g), c, m)
            full[:, views] = gamma.cpu()
            files.write_gaussians(raw.first_frame + f, g, full.numpy(), cams.names)
        lap("gaussian splatting + object ids")

        tables, errors = _estimate_poses(raw, frames, labels, m, cfg, min_pixels, report, progress)
        for v, cam in enumerate(cams.names):
            by_video_frame = [{o: {raw.first_frame + f: value for f, value in per_frame.items()}
                               for o, per_frame in table[v].items()} for table in (tables, errors)]
            files.write_object_poses(cam, *by_video_frame)
        lap("object poses")

        result = {"raw_scene": str(raw_dir), "objects": m, "frames": total, "cameras": cams.names,
                  "mask_ids": {cams.names[v]: {str(k): g for k, g in mapping[v].items()} for v in range(c)},
                  "config": asdict(cfg), **asdict(report)}
        (tmp / "prepare_report.json").write_text(json.dumps(result, indent=1))
        shutil.rmtree(out, ignore_errors=True)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return result
