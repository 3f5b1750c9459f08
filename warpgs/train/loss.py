"""The training loss (per predicted frame lambda_rend L1(render, image) + lambda_pos Huber(pred, pseudo label))
and the augmentations applied to a sample before it: a rotation about gravity, a subset of the cameras."""

from __future__ import annotations

import dataclasses
import math

import torch

from ..core.cameras import Cameras
from ..core.gaussians import Gaussians
from ..core.raster import render
from ..data import Sample
from ..model import DynamicsModel
from ..model.rotations import quat_multiply
from ..utils.checks import trusted_values
from .config import LossConfig, TrainConfig

__all__ = ["position_loss", "batch_loss", "rotate_sample", "some_views"]


def some_views(s: Sample, views: list[int]) -> Sample:
    """A sample seen by some of its cameras only (the released code's ``view_num``)."""
    return dataclasses.replace(s, cameras=s.cameras[views], images=None if s.images is None else s.images[:, views],
                               labels=None if s.labels is None else s.labels[:, views])


def rotate_sample(s: Sample, angle: float) -> Sample:
    """Rotate a sample's world (Gaussians, pseudo labels, cameras) about the gravity axis through the origin."""
    c, sn = math.cos(angle), math.sin(angle)
    R = torch.tensor([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
    T = torch.eye(4)
    T[:3, :3] = R
    q = torch.tensor([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])
    g = s.gaussians.replace(means=s.gaussians.means @ R.T, quats=quat_multiply(q, s.gaussians.quats))
    return dataclasses.replace(s, gaussians=g, positions=s.positions @ R.T, quats=quat_multiply(q, s.quats),
                               cameras=s.cameras.transformed(T))


def position_loss(x: torch.Tensor, target: torch.Tensor, loss: LossConfig) -> torch.Tensor:
    """(N,) Huber of each Gaussian's predicted position against its pseudo label (see LossConfig)."""
    s = loss.position_scale
    huber = torch.nn.functional.huber_loss(x * s, target * s, delta=loss.huber_delta, reduction="none")
    return huber.sum(1) if loss.position_sum_xyz else huber.mean(1)


def batch_loss(model: DynamicsModel, samples: list[Sample], cfg: TrainConfig) -> torch.Tensor:
    """Per-sample loss (B,): mean over the K steps of lambda_rend L1 + lambda_pos Huber."""
    g = Gaussians.pack([s.gaussians for s in samples])
    device = g.device
    positions = torch.cat([s.positions for s in samples], dim=1)
    quats = torch.cat([s.quats for s in samples], dim=1)
    per_scene = len(samples[0].cameras)
    scene = g.scene_ids()
    counts = g.scene_offsets.diff().float()
    history, q = list(positions[:3]), quats[2]
    total = torch.zeros(len(samples), device=device)
    if cfg.loss.lambda_rend > 0:
        cams = Cameras.cat([s.cameras for s in samples])
        camera_scenes = torch.arange(len(samples), device=device).repeat_interleave(per_scene)
        if any(s.images is None or s.images.dtype != torch.uint8 for s in samples):
            raise TypeError("samples: the rendering loss needs every Sample's images as uint8 RGB (Sample.images), got "
                            f"{sorted({str(None if s.images is None else s.images.dtype) for s in samples})}")
        images = torch.cat([s.images for s in samples], dim=1).float() / 255.0  # (K, B*C, H, W, 3) in [0, 1]
    for k in range(cfg.future):
        x, q = model(torch.stack(history[-3:]), q, g.object_ids, g.offsets)
        history.append(x)
        if cfg.loss.lambda_rend > 0:
            with trusted_values():  # the model's own outputs; a NaN shows in the loss, which the loop checks
                out = render(g.replace(means=x, quats=q), cams, camera_scenes=camera_scenes)
            l1 = (out.rgb - images[k]).abs().flatten(1).mean(1).reshape(len(samples), per_scene).mean(1)
            total = total + cfg.loss.lambda_rend * l1
        if cfg.loss.lambda_pos > 0:
            per_point = position_loss(x, positions[3 + k], cfg.loss)
            per_scene_sum = torch.zeros(len(samples), device=device).index_add(0, scene, per_point)
            total = total + cfg.loss.lambda_pos * per_scene_sum / counts
    return total / cfg.future
