"""USD export of rollouts (and reading them back).

Stage layout, one scene per ``Rollout``::

    /World                                   Xform, default prim
      /<scene>                               Xform
        /splats                              UsdVol.ParticleField3DGaussianSplat: time-sampled
                                             positions, orientations and extent; scales (linear),
                                             opacities (linear), SH degree and coefficients
                                             ((d+1)^2 float3 per Gaussian, as the schema orders them);
                                             warpgs:objectIds int[] per Gaussian
        /objects/object_<k>                  Xform, time-sampled rigid transform from frame 0
          /points                            UsdGeom.Points (frame-0 centres, widths, colours)
        /cameras/<name>                      UsdGeom.Camera per rig camera

Stage metadata: upAxis Z, metersPerUnit 1, timeCodesPerSecond = framesPerSecond = fps,
time codes 0 .. T-1 (one per frame). The format follows the suffix: ``.usda`` is text
(slow for big rollouts), ``.usdc`` and ``.usd`` are binary crate files.
Camera lenses are in millimetres with a 0.01 mm pixel pitch (horizontalAperture =
width / 100 mm); the image size is kept in ``warpgs:imageSize`` so reading the stage
back gives the exact intrinsics. OpenUSD (pxr) is imported where it is used, so that
``import warpgs`` does not load it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ..core.cameras import Cameras
from ..core.gaussians import Gaussians, sh_coeffs_for_degree
from ..utils.atomic import atomic_write
from ..utils.bridge import wxyz_to_xyzw, xyzw_to_wxyz
from ..utils.conventions import SH_C0
from .rollout import Rollout, usd_name

__all__ = ["export_usd", "read_usd"]

SUFFIXES = (".usd", ".usda", ".usdc")
PIXEL_PITCH_MM = 0.01  # sensor pixel size the camera apertures are expressed in
_CV_TO_USD_CAMERA = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV (+Z forward, +Y down) <-> USD (-Z forward, +Y up)


def _check_path(path) -> Path:
    path = Path(path)
    if path.suffix.lower() not in SUFFIXES:
        raise ValueError(f"path: expected a {', '.join(SUFFIXES)} file, got {str(path)!r}")
    return path


def _gf_matrix(m: np.ndarray):
    from pxr import Gf

    return Gf.Matrix4d(m.T.tolist())  # Gf multiplies row vectors: store the transpose


def _np_matrix(m) -> np.ndarray:
    return np.array(m, dtype=np.float64).T


def _write_cameras(stage, root: str, cameras: Cameras) -> None:
    from pxr import Gf, Sdf, UsdGeom

    K, c2w = cameras.K.detach().cpu().double().numpy(), cameras.c2w.detach().cpu().double().numpy()
    names = cameras.names
    for c in range(len(cameras)):
        fx, fy, cx, cy = K[c, 0, 0], K[c, 1, 1], K[c, 0, 2], K[c, 1, 2]
        cam = UsdGeom.Camera.Define(stage, f"{root}/cameras/{usd_name(names[c])}")
        cam.CreateFocalLengthAttr(float(fx * PIXEL_PITCH_MM))
        cam.CreateHorizontalApertureAttr(float(cameras.width * PIXEL_PITCH_MM))
        cam.CreateVerticalApertureAttr(float(cameras.height * PIXEL_PITCH_MM * fx / fy))
        cam.CreateHorizontalApertureOffsetAttr(float((cx - cameras.width / 2) * PIXEL_PITCH_MM))
        cam.CreateVerticalApertureOffsetAttr(float(-(cy - cameras.height / 2) * PIXEL_PITCH_MM * fx / fy))
        cam.CreateClippingRangeAttr(Gf.Vec2f(0.01, 100.0))
        cam.AddTransformOp().Set(_gf_matrix(c2w[c] @ _CV_TO_USD_CAMERA))
        prim = cam.GetPrim()
        prim.CreateAttribute("warpgs:imageSize", Sdf.ValueTypeNames.Int2, custom=True).Set(
            Gf.Vec2i(cameras.width, cameras.height))
        prim.CreateAttribute("warpgs:name", Sdf.ValueTypeNames.String, custom=True).Set(names[c])


def _read_cameras(stage, root) -> Cameras | None:
    from pxr import Usd, UsdGeom

    prims = [p for p in Usd.PrimRange(root) if p.IsA(UsdGeom.Camera)]
    if not prims:
        return None
    Ks, w2cs, names, sizes = [], [], [], set()
    for prim in prims:
        cam = UsdGeom.Camera(prim)
        size = prim.GetAttribute("warpgs:imageSize").Get()
        if size is None:
            raise ValueError(f"{prim.GetPath()}: no warpgs:imageSize (not written by warpgs.export_usd)")
        w, h = int(size[0]), int(size[1])
        sizes.add((w, h))
        fx = cam.GetFocalLengthAttr().Get() / PIXEL_PITCH_MM
        fy = fx * h * PIXEL_PITCH_MM / cam.GetVerticalApertureAttr().Get()
        cx = cam.GetHorizontalApertureOffsetAttr().Get() / PIXEL_PITCH_MM + w / 2
        cy = -cam.GetVerticalApertureOffsetAttr().Get() / PIXEL_PITCH_MM * fy / fx + h / 2
        Ks.append([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        c2w = _np_matrix(UsdGeom.Xformable(prim).GetLocalTransformation()) @ _CV_TO_USD_CAMERA
        w2cs.append(np.linalg.inv(c2w))
        names.append(prim.GetAttribute("warpgs:name").Get() or prim.GetName())
    if len(sizes) != 1:
        raise ValueError(f"{root.GetPath()}: cameras of different image sizes {sorted(sizes)}")
    (w, h), = sizes
    return Cameras(torch.tensor(np.array(Ks)), torch.tensor(np.array(w2cs)), w, h, names=names)


def _dc_colours(g: Gaussians) -> np.ndarray:
    return np.clip(g.sh[:, 0].detach().cpu().double().numpy() * SH_C0 + 0.5, 0, 1).astype(np.float32)


def _write_rollout(stage, r: Rollout) -> None:
    from pxr import Gf, Sdf, UsdGeom, UsdVol, Vt

    root = f"/World/{r.name}"
    UsdGeom.Xform.Define(stage, root)
    g = r.gaussians.detach()
    positions = r.positions.detach().cpu().float().numpy()
    quats = torch.nn.functional.normalize(r.quats.detach().cpu().float(), dim=-1)
    orientations = wxyz_to_xyzw(quats).numpy()
    splats = UsdVol.ParticleField3DGaussianSplat.Define(stage, f"{root}/splats")
    prim = splats.GetPrim()
    pos_attr = UsdVol.ParticleFieldPositionAttributeAPI(prim).CreatePositionsAttr()
    rot_attr = UsdVol.ParticleFieldOrientationAttributeAPI(prim).CreateOrientationsAttr()
    extent_attr = splats.CreateExtentAttr()
    scales = g.scales.cpu().float().numpy()
    radius = 3.0 * scales.max(1, keepdims=True) if len(g) else np.zeros((0, 1), np.float32)  # 3-sigma extent
    for t in range(r.num_frames):
        pos_attr.Set(Vt.Vec3fArray.FromNumpy(positions[t]), t)
        rot_attr.Set(Vt.QuatfArray.FromNumpy(orientations[t]), t)
        if len(g):
            lo, hi = (positions[t] - radius).min(0), (positions[t] + radius).max(0)
            extent_attr.Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]), t)
    UsdVol.ParticleFieldScaleAttributeAPI(prim).CreateScalesAttr(Vt.Vec3fArray.FromNumpy(scales))
    UsdVol.ParticleFieldOpacityAttributeAPI(prim).CreateOpacitiesAttr(
        Vt.FloatArray.FromNumpy(g.opacities.cpu().float().numpy()))
    sh_api = UsdVol.ParticleFieldSphericalHarmonicsAttributeAPI(prim)
    sh_api.CreateRadianceSphericalHarmonicsDegreeAttr(g.sh_degree)
    sh_api.CreateRadianceSphericalHarmonicsCoefficientsAttr(
        Vt.Vec3fArray.FromNumpy(g.sh.cpu().float().numpy().reshape(-1, 3)))
    ids = r.hard_object_ids.cpu().numpy()
    prim.CreateAttribute("warpgs:objectIds", Sdf.ValueTypeNames.IntArray, custom=True).Set(
        Vt.IntArray.FromNumpy(ids.astype(np.int32)))
    prim.SetCustomDataByKey("warpgs:inputFrames", r.input_frames)

    transforms = r.object_transforms().numpy()
    colours, widths = _dc_colours(g), 2 * scales.mean(1) if len(g) else np.zeros(0, np.float32)
    for k in range(transforms.shape[1]):
        xform = UsdGeom.Xform.Define(stage, f"{root}/objects/object_{k:02d}")
        op = xform.AddTransformOp()
        for t in range(r.num_frames):
            op.Set(_gf_matrix(transforms[t, k]), t)
        mine = ids == k
        points = UsdGeom.Points.Define(stage, f"{root}/objects/object_{k:02d}/points")
        points.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(positions[0][mine])))
        points.CreateWidthsAttr(Vt.FloatArray.FromNumpy(np.ascontiguousarray(widths[mine])))
        points.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set(
            Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(colours[mine])))
    if r.cameras is not None:
        _write_cameras(stage, root, r.cameras)


def export_usd(rollouts: Rollout | Sequence[Rollout], path: str | os.PathLike, fps: float = 30.0) -> Path:
    """Write one or more rollouts to a USD stage at ``path`` (.usd, .usda or .usdc), atomically.

    Each rollout becomes ``/World/<rollout.name>`` (names must differ); time code t is frame t,
    played at ``fps`` frames per second. Returns the path written.
    """
    from pxr import Sdf, Usd, UsdGeom

    path = _check_path(path)
    rollouts = [rollouts] if isinstance(rollouts, Rollout) else list(rollouts)
    if not rollouts or not all(isinstance(r, Rollout) for r in rollouts):
        raise TypeError("rollouts: expected a warpgs.Rollout or a non-empty sequence of them")
    names = [r.name for r in rollouts]
    if len(set(names)) != len(names):
        raise ValueError(f"rollouts: scene names must be unique, got {names}")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not np.isfinite(fps) or fps <= 0:
        raise ValueError(f"fps: expected a positive number, got {fps!r}")
    with atomic_write(path) as tmp:
        layer = Sdf.Layer.CreateNew(str(tmp), args={"format": "usda" if path.suffix.lower() == ".usda" else "usdc"})
        stage = Usd.Stage.Open(layer)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        stage.SetTimeCodesPerSecond(float(fps))
        stage.SetFramesPerSecond(float(fps))
        stage.SetStartTimeCode(0)
        stage.SetEndTimeCode(max(r.num_frames for r in rollouts) - 1)
        world = UsdGeom.Xform.Define(stage, "/World")
        stage.SetDefaultPrim(world.GetPrim())
        for r in rollouts:
            _write_rollout(stage, r)
        layer.Save()
    return path


def _read_rollout(stage, prim) -> Rollout:
    from pxr import UsdVol

    pos_attr = UsdVol.ParticleFieldPositionAttributeAPI(prim).GetPositionsAttr()
    rot_attr = UsdVol.ParticleFieldOrientationAttributeAPI(prim).GetOrientationsAttr()
    times = pos_attr.GetTimeSamples()
    if not times or rot_attr.GetTimeSamples() != times:
        raise ValueError("positions and orientations must share their time samples")
    positions = np.stack([np.array(pos_attr.Get(t), dtype=np.float32).reshape(-1, 3) for t in times])
    orientations = np.stack([np.array(rot_attr.Get(t), dtype=np.float32).reshape(-1, 4) for t in times])
    n = positions.shape[1]
    scales = np.array(UsdVol.ParticleFieldScaleAttributeAPI(prim).GetScalesAttr().Get(), np.float32)
    opacities = np.array(UsdVol.ParticleFieldOpacityAttributeAPI(prim).GetOpacitiesAttr().Get(), np.float32)
    sh_api = UsdVol.ParticleFieldSphericalHarmonicsAttributeAPI(prim)
    degree = sh_api.GetRadianceSphericalHarmonicsDegreeAttr().Get()
    sh = np.array(sh_api.GetRadianceSphericalHarmonicsCoefficientsAttr().Get(), np.float32)
    ids = prim.GetAttribute("warpgs:objectIds").Get()
    if not isinstance(degree, int) or not 0 <= degree <= 3:
        raise ValueError(f"radiance:sphericalHarmonicsDegree is {degree!r}, expected 0..3")
    if scales.shape != (n, 3) or opacities.shape != (n,) or sh.shape != (n * sh_coeffs_for_degree(degree), 3) \
            or ids is None or len(ids) != n:
        raise ValueError(f"scales / opacities / SH coefficients / warpgs:objectIds do not match {n} Gaussians")
    quats = xyzw_to_wxyz(torch.from_numpy(orientations))
    op = torch.from_numpy(opacities).clamp(1e-7, 1 - 1e-7)
    g = Gaussians(torch.from_numpy(positions[0]), quats[0], torch.from_numpy(scales).log(), torch.logit(op),
                  torch.from_numpy(sh).reshape(n, -1, 3), object_ids=torch.tensor(np.array(ids), dtype=torch.int64))
    scene = prim.GetParent()
    frames = prim.GetCustomDataByKey("warpgs:inputFrames")
    return Rollout(g, torch.from_numpy(positions), quats, _read_cameras(stage, scene), scene.GetName(),
                   input_frames=frames if isinstance(frames, int) else 0)


def _message(e: Exception) -> str:
    """An exception's text, short; pxr's parser errors may quote undecodable bytes."""
    try:
        return str(e).strip()[:300]
    except UnicodeError:
        return type(e).__name__


def read_usd(path: str | os.PathLike) -> list[Rollout]:
    """The rollouts of a stage written by :func:`export_usd` (hard object ids, float32).

    A damaged or foreign stage gives a ValueError naming the file and the prim.
    """
    from pxr import Usd, UsdVol

    path = _check_path(path)
    if not path.is_file():
        raise ValueError(f"path: {str(path)!r} does not exist")
    try:
        stage = Usd.Stage.Open(str(path))
    except RuntimeError as e:  # pxr.Tf.ErrorException: the layer does not parse
        raise ValueError(f"{path}: not a readable USD stage ({_message(e)})") from e
    if stage is None:
        raise ValueError(f"{path}: not a readable USD stage")
    out = []
    for prim in stage.Traverse():
        if prim.IsA(UsdVol.ParticleField3DGaussianSplat):
            try:
                out.append(_read_rollout(stage, prim))
            except (ValueError, TypeError, RuntimeError) as e:
                raise ValueError(f"{path}:{prim.GetPath()}: {_message(e)}") from e
    if not out:
        raise ValueError(f"{path}: no ParticleField3DGaussianSplat prims")
    return out
