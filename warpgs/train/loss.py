"""The training loss (per predicted frame lambda_rend L1(render, image) + lambda_pos Huber(pred, pseudo label))
and the augmentations applied to a sample before it: one contact group of its objects, a rotation about
gravity, a subset of the cameras."""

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

__all__ = ["CONTACT_GAP_M", "contact_groups", "isolate_contact_group", "position_loss", "batch_loss", "rotate_sample",
           "some_views"]

# Two objects whose Gaussians come within this gap (plus what each moves in a frame) at some frame of a
# window may touch in it. Contacting faces hide each other, so their Gaussians lie about one spacing
# apart (about 1 cm at 100 an object): 3 cm is well above it.
CONTACT_GAP_M = 0.03


def some_views(s: Sample, views: list[int]) -> Sample:
    """A sample seen by some of its cameras only (the released code's ``view_num``)."""
    return dataclasses.replace(s, cameras=s.cameras[views], images=None if s.images is None else s.images[:, views],
                               labels=None if s.labels is None else s.labels[:, views])


def contact_groups(positions: torch.Tensor, object_ids: torch.Tensor) -> list[list[int]]:
    """The objects of a window in groups that touch nothing outside their group at any of its frames.

    ``positions`` (F, N, 3) [m] are the window's Gaussians at its frames, ``object_ids`` their hard ids (N,).
    Objects a and b are joined when at some frame their closest Gaussians are nearer than ``CONTACT_GAP_M``
    plus the most any Gaussian of a and of b moves in a frame (a contact between two frames is within
    that reach of both). Groups are the connected components, each a sorted list of object ids, ordered by
    their first id.
    """
    if positions.ndim != 3 or positions.shape[2] != 3 or object_ids.shape != positions.shape[1:2]:
        raise ValueError(f"positions, object_ids: expected (F, N, 3) and (N,), got {tuple(positions.shape)} and "
                         f"{tuple(object_ids.shape)}")
    objects = torch.unique(object_ids).tolist()
    points = [positions[:, object_ids == o] for o in objects]
    reach = [float((p[1:] - p[:-1]).norm(dim=-1).max()) if len(p) > 1 else 0.0 for p in points]
    low = [p.amin(dim=1) for p in points]  # (F, 3) bounding boxes a frame: most pairs are far apart
    high = [p.amax(dim=1) for p in points]
    parent = list(range(len(objects)))

    def root(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    for a in range(len(objects)):
        for b in range(a + 1, len(objects)):
            gap = CONTACT_GAP_M + reach[a] + reach[b]
            box_gap = (torch.maximum(low[a], low[b]) - torch.minimum(high[a], high[b])).clamp(min=0).norm(dim=-1)
            if bool((box_gap >= gap).all()) or root(a) == root(b):
                continue
            if float(torch.cdist(points[a], points[b]).amin()) < gap:
                parent[root(b)] = root(a)
    groups: dict[int, list[int]] = {}
    for i, o in enumerate(objects):
        groups.setdefault(root(i), []).append(o)
    return sorted(groups.values())


def isolate_contact_group(s: Sample, choice: float) -> Sample:
    """The sample with only one contact group of its objects (``contact_groups`` over its frames), the
    ``choice`` (in [0, 1)) share of the way through the groups; the others' Gaussians are removed.

    In a rigid-body world objects act on each other only by touching, so the kept group moves as it did:
    the pseudo labels stay exact, and the model sees objects alone or in small groups, whose motion the
    scenes' crowded windows rarely show. The images and labels show every object, so they are dropped
    (a loss that renders cannot use this). A window of one group is returned as it is.
    """
    if not 0.0 <= choice < 1.0:
        raise ValueError(f"choice: expected a number in [0, 1), got {choice!r}")
    ids = s.gaussians.object_ids
    if ids is None:
        raise ValueError(f"sample {s.scene}: its Gaussians have no object ids, so no contact groups")
    hard = ids if ids.ndim == 1 else ids.argmax(dim=1)
    groups = contact_groups(s.positions, hard)
    if len(groups) == 1:
        return s
    kept = torch.tensor(groups[int(choice * len(groups))], device=hard.device)
    keep = torch.isin(hard, kept)
    if ids.ndim == 1:
        new_ids = torch.searchsorted(kept, ids[keep])  # 0 .. len(kept) - 1, in the objects' order
    else:
        new_ids = ids[keep][:, kept]
        new_ids = new_ids / new_ids.sum(dim=1, keepdim=True)  # > 0: each row's largest share is kept
    g = s.gaussians.subset(keep).replace(object_ids=new_ids)
    return dataclasses.replace(s, gaussians=g, positions=s.positions[:, keep], quats=s.quats[:, keep], images=None,
                               labels=None)


def rotate_sample(s: Sample, angle: float) -> Sample:
    """Rotate a sample's world (Gaussians, pseudo labels, cameras) about the gravity axis through the origin."""
    c, sn = math.cos(angle), math.sin(angle)
    # Built on the sample's device (it is augmented there, after the copy), in each tensor's dtype.
    R = torch.tensor([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64, device=s.positions.device)
    T = torch.eye(4, dtype=torch.float64, device=R.device)
    T[:3, :3] = R
    q = torch.tensor([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)], dtype=torch.float64, device=R.device)
    means, quats = s.gaussians.means, s.gaussians.quats
    g = s.gaussians.replace(means=means @ R.T.to(means), quats=quat_multiply(q.to(quats), quats))
    return dataclasses.replace(s, gaussians=g, positions=s.positions @ R.T.to(s.positions),
                               quats=quat_multiply(q.to(s.quats), s.quats), cameras=s.cameras.transformed(T))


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
