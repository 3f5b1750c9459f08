"""How a model changes each moving object's speed in one step, against the pseudo labels, by contact slip.

A rolling ball keeps its speed and a sliding object loses about mu g a frame to friction: a model that
learned collision dynamics tells the two apart by the object's slip at the table (zero when it rolls,
its sliding velocity when it slides). A model that slows every moving object alike has learned a mean
friction instead, and its rollouts stop a rolling ball that should roll on (docs/results.md, "The learned
friction"). ``python -m warpgs.eval --speed-change`` prints this table.
"""

from __future__ import annotations

import torch
from tqdm import tqdm

from ..core import ops
from ..data import SceneDataset
from ..model import DynamicsModel
from ..model.priors import contact_slip

__all__ = ["SLIP_EDGES_CM", "MIN_SPEED_CM", "speed_changes", "speed_change_table"]

SLIP_EDGES_CM = (1.0, 2.5)  # slip bins [cm / frame]: rolling or resting, slipping, sliding
MIN_SPEED_CM = 1.0  # [cm / frame] objects slower than this over the last input frame are left out


def speed_changes(model: DynamicsModel, dataset: SceneDataset, device: str | torch.device = "cpu",
                  progress: bool = False) -> list[dict]:
    """One row per moving object and window start of every scene of ``dataset``.

    Each window is the three frames s .. s + 2 of the scene's pseudo labels (its Gaussians of frame 0
    moved by the object poses, over every frame the poses cover, as training windows are) and the label
    of s + 3. Objects are the hard (vote, denoised) ids also when the dataset reads soft ones: the model
    gets the soft ids, the centres and slips are each object's own Gaussians (a soft id's argmax puts a
    few stray Gaussians far from their object). ``model`` is moved to ``device`` and set to eval mode.

    Per object moving at least ``MIN_SPEED_CM`` over the last input frame (centre motion in the table
    plane): ``speed`` [cm / frame], ``slip`` (the horizontal contact slip from s + 1 to s + 2,
    ``model.priors.contact_slip``) [cm / frame], the labels' ``target`` and the model's ``predicted``
    change of the speed along the last motion [cm / frame], ``kind`` (gt/ kinds of simulated scenes, else
    "object"), ``scene`` (its name) and ``start`` (s).
    """
    if not isinstance(model, DynamicsModel):
        raise TypeError(f"model: expected a warpgs.DynamicsModel, got {type(model).__name__}")
    model = model.to(device).eval()
    rows = []
    for scene in tqdm(dataset.scenes, desc="speed change", disable=not progress):
        g = scene.gaussians(0, dataset.id_mode)
        ids = g.object_ids if dataset.id_mode == "vote" else scene.gaussians(0, "vote").object_ids
        x, q = scene.moved(g.replace(object_ids=ids), 0, range(len(scene.poses)))
        objects, group = torch.unique(ids, return_inverse=True)
        gt = scene.ground_truth()
        kinds = [str(gt["kinds"][int(o)]) if gt is not None else "object" for o in objects]
        x, q, group = x.to(device), q.to(device), group.to(device)
        count = len(objects)
        centres = torch.stack([ops.voxel_pool(frame, group, count) for frame in x])  # (F, G, 3)
        for s in range(len(x) - 3):
            with torch.no_grad():
                predicted, _ = model(x[s:s + 3], q[s + 2], g.object_ids.to(device))
                slip = contact_slip(x[s + 1], x[s + 2], group, count)[:, :2].norm(dim=1)
            predicted_centres = ops.voxel_pool(predicted, group, count)
            last = (centres[s + 2] - centres[s + 1])[:, :2]
            speed = last.norm(dim=1)
            along = last / speed.clamp_min(1e-9)[:, None]
            target = ((centres[s + 3] - centres[s + 2])[:, :2] * along).sum(1) - speed
            change = ((predicted_centres - centres[s + 2])[:, :2] * along).sum(1) - speed
            for j in torch.nonzero(speed * 100 >= MIN_SPEED_CM).flatten().tolist():
                rows.append({"scene": scene.name, "start": s, "kind": kinds[j], "speed": 100 * float(speed[j]),
                             "slip": 100 * float(slip[j]), "target": 100 * float(target[j]),
                             "predicted": 100 * float(change[j])})
    return rows


def speed_change_table(rows: list[dict]) -> str:
    """Markdown: per object kind and slip bin, the mean speed, the labels' and the model's speed change."""
    edges = (0.0, *SLIP_EDGES_CM, float("inf"))
    lines = ["| objects | slip [cm / frame] | n | speed [cm / frame] | labels' speed change | model's | difference |",
             "|---|---|---|---|---|---|---|"]
    for kind in sorted({r["kind"] for r in rows}):
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = [r for r in rows if r["kind"] == kind and lo <= r["slip"] < hi]
            if not sel:
                continue
            mean = {k: sum(r[k] for r in sel) / len(sel) for k in ("speed", "target", "predicted")}
            span = f"{lo:g} – {hi:g}" if hi != float("inf") else f"≥ {lo:g}"
            lines.append(f"| {kind} | {span} | {len(sel)} | {mean['speed']:.2f} | {mean['target']:+.2f} | "
                         f"{mean['predicted']:+.2f} | {mean['predicted'] - mean['target']:+.2f} |")
    if len(lines) == 2:
        return f"No object moved at least {MIN_SPEED_CM:g} cm a frame in any window."
    return "\n".join(lines)
