"""python -m warpgs.train: train the dynamics model by K-step rollouts (paper Sec. 3.6).

    python -m warpgs.train                                   # quick preset on the embedded default data
    python -m warpgs.train --preset paper --data /data/gs_physics --run runs/paper
    python -m warpgs.train --set epochs=10 --set batch_size=2 --resume --run runs/quick

From three input frames the model predicts K frames autoregressively; the loss
is (1/BK) sum (lambda_rend L1(render, image) + lambda_pos Huber(pred, pseudo label)),
rendered over every camera of the frame. Adam with two x0.1 steps; an epoch
samples each scene ``samples_per_scene`` times, uniformly or by hard-example
mining (after each epoch every window is scored and sampled in proportion to
its loss). The run folder holds the resolved config, a checkpoint written
atomically after every epoch (``--resume`` continues from it exactly), a
metrics log (metrics.jsonl and TensorBoard), the final model and its evaluation.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import random
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from .atomic import atomic_write
from .cameras import Cameras
from .data import Sample, SceneDataset, default_dataset_root
from .gaussians import Gaussians
from .model import DynamicsModel, ModelConfig
from .model.rotations import quat_multiply
from .render import render

__all__ = ["TrainConfig", "PRESETS", "train", "batch_loss"]


@dataclass(kw_only=True)
class TrainConfig:
    """Training configuration; ``data=None`` means the embedded default dataset."""

    data: str | None = None
    scenarios: tuple[str, ...] = ("bowling", "cube_stacks")
    future: int = 3  # K
    batch_size: int = 12
    epochs: int = 50
    samples_per_scene: int = 10
    lr: float = 1e-3
    milestones: tuple[float, float] = (0.6, 0.85)  # fractions of the epochs where lr is multiplied by 0.1
    lambda_rend: float = 3.0
    lambda_pos: float = 1.0
    huber_delta: float = 0.05  # [m]
    hard_example_mining: bool = True
    rotation_augmentation: bool = False
    id_mode: str = "vote"
    seed: int = 0
    evaluate: bool = True
    model: dict = field(default_factory=dict)  # ModelConfig fields


PRESETS = {
    "quick": dict(batch_size=4, epochs=5, samples_per_scene=4, hard_example_mining=False,
                  rotation_augmentation=True),
    "paper": dict(batch_size=12, epochs=50, samples_per_scene=10, hard_example_mining=True,
                  rotation_augmentation=False),
}


def _rotate_sample(s: Sample, angle: float) -> Sample:
    """Rotate a sample's world (Gaussians, pseudo labels, cameras) about the gravity axis through the origin."""
    c, sn = math.cos(angle), math.sin(angle)
    R = torch.tensor([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
    T = torch.eye(4)
    T[:3, :3] = R
    q = torch.tensor([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])
    g = s.gaussians.replace(means=s.gaussians.means @ R.T, quats=quat_multiply(q, s.gaussians.quats))
    return dataclasses.replace(s, gaussians=g, positions=s.positions @ R.T, quats=quat_multiply(q, s.quats),
                               cameras=s.cameras.transformed(T))


def batch_loss(model: DynamicsModel, samples: list[Sample], cfg: TrainConfig) -> torch.Tensor:
    """Per-sample loss (B,): mean over the K steps of lambda_rend L1 + lambda_pos Huber."""
    g = Gaussians.pack([s.gaussians for s in samples])
    positions = torch.cat([s.positions for s in samples], dim=1)
    quats = torch.cat([s.quats for s in samples], dim=1)
    cams = Cameras.cat([s.cameras for s in samples])
    per_scene = len(samples[0].cameras)
    camera_scenes = torch.arange(len(samples)).repeat_interleave(per_scene)
    images = torch.cat([s.images for s in samples], dim=1)  # (K, B*C, H, W, 3)
    scene = g.scene_ids()
    counts = g.scene_offsets.diff().float()
    history, q = list(positions[:3]), quats[2]
    total = torch.zeros(len(samples))
    for k in range(cfg.future):
        x, q = model(torch.stack(history[-3:]), q, g.object_ids, g.offsets)
        history.append(x)
        out = render(g.replace(means=x, quats=q), cams, camera_scenes=camera_scenes)
        l1 = (out.rgb - images[k]).abs().flatten(1).mean(1).reshape(len(samples), per_scene).mean(1)
        huber = torch.nn.functional.huber_loss(x, positions[3 + k], delta=cfg.huber_delta, reduction="none").mean(1)
        pos = torch.zeros(len(samples)).index_add(0, scene, huber) / counts
        total = total + cfg.lambda_rend * l1 + cfg.lambda_pos * pos
    return total / cfg.future


def _rng_state() -> dict:
    """RNG states as plain lists and tensors, so checkpoints load with ``weights_only=True``."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {"python": random.getstate(), "numpy": [name, keys.tolist(), pos, has_gauss, cached],
            "torch": torch.get_rng_state()}


def _set_rng_state(state: dict) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, np.array(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])


def _epoch_plan(ds: SceneDataset, weights: list[np.ndarray], cfg: TrainConfig, rng: np.random.Generator) -> list:
    """Window indices of one epoch: each scene ``samples_per_scene`` times, by uniform or HEM weights."""
    plan = []
    offset = 0
    for i, scene in enumerate(ds.scenes):
        n = len(scene.gs_frames) - cfg.future + 1
        p = weights[i] / weights[i].sum()
        plan += list(offset + rng.choice(n, size=cfg.samples_per_scene, p=p))
        offset += n
    rng.shuffle(plan)
    return plan


def train(cfg: TrainConfig, run_dir: Path, resume: bool = False, stop_after_steps: int | None = None,
          progress: bool = True) -> DynamicsModel:
    """Train (or resume) into ``run_dir``; returns the model. ``stop_after_steps`` interrupts (for tests)."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    root = Path(cfg.data) if cfg.data else default_dataset_root(progress=progress)
    resolved = {**dataclasses.asdict(cfg), "data": str(root)}
    ckpt_path = run_dir / "checkpoint.pt"
    if resume and (run_dir / "config.json").exists():
        saved = json.loads((run_dir / "config.json").read_text())
        if {k: v for k, v in saved.items() if k != "epochs"} != json.loads(json.dumps(
                {k: v for k, v in resolved.items() if k != "epochs"})):
            raise ValueError(f"--resume: {run_dir / 'config.json'} differs from this run's configuration")
    with atomic_write(run_dir / "config.json") as tmp:
        tmp.write_text(json.dumps(resolved, indent=1))
    torch.manual_seed(cfg.seed)
    random.seed(cfg.seed)
    np.random.seed(cfg.seed)
    datasets = [SceneDataset(root, s, "train", cfg.future, cfg.id_mode) for s in cfg.scenarios]
    model = DynamicsModel(ModelConfig(**cfg.model))
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    milestones = sorted({max(1, round(f * cfg.epochs)) for f in cfg.milestones})
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=milestones, gamma=0.1)
    weights = [[np.ones(len(sc.gs_frames) - cfg.future + 1) for sc in ds.scenes] for ds in datasets]
    start_epoch, step = 0, 0
    if resume and ckpt_path.exists():
        ckpt = torch.load(ckpt_path, weights_only=True)  # loading never executes code
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        weights = [[np.asarray(w) for w in per_ds] for per_ds in ckpt["weights"]]
        start_epoch, step = ckpt["epoch"], ckpt["step"]
        _set_rng_state(ckpt["rng"])
    log = run_dir / "metrics.jsonl"
    from torch.utils.tensorboard import SummaryWriter

    board = SummaryWriter(str(run_dir / "tensorboard"))
    for epoch in range(start_epoch, cfg.epochs):
        epoch_rng = np.random.default_rng([cfg.seed, epoch])
        batches = []
        for d, ds in enumerate(datasets):
            plan = _epoch_plan(ds, weights[d], cfg, epoch_rng)
            batches += [(d, plan[i:i + cfg.batch_size]) for i in range(0, len(plan), cfg.batch_size)]
        order = epoch_rng.permutation(len(batches))
        bar = tqdm(order, desc=f"epoch {epoch + 1}/{cfg.epochs}", disable=not progress)
        model.train()
        for b in bar:
            d, windows = batches[b]
            samples = [datasets[d][int(w)] for w in windows]
            if cfg.rotation_augmentation:
                samples = [_rotate_sample(s, float(epoch_rng.uniform(0, 2 * math.pi))) for s in samples]
            loss = batch_loss(model, samples, cfg).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            step += 1
            bar.set_postfix(loss=f"{loss.item():.4f}")
            board.add_scalar("train/loss", loss.item(), step)
            board.add_scalar("train/lr", opt.param_groups[0]["lr"], step)
            with open(log, "a") as f:
                f.write(json.dumps({"epoch": epoch, "step": step, "loss": loss.item(), "time": time.time()}) + "\n")
            if stop_after_steps is not None and step >= stop_after_steps:
                board.close()
                return model
        sched.step()
        if cfg.hard_example_mining:
            weights = _score_windows(model, datasets, cfg)
        with atomic_write(ckpt_path) as tmp:
            torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                        "weights": [[w.tolist() for w in per_ds] for per_ds in weights], "epoch": epoch + 1, "step": step, "rng": _rng_state()}, tmp)
    board.close()
    model.save(run_dir / "model.pt")
    if cfg.evaluate:
        from .evaluate import evaluate_run

        print(evaluate_run(run_dir, root, progress=progress))
    return model


def _score_windows(model: DynamicsModel, datasets, cfg: TrainConfig) -> list:
    """Hard-example mining: every window's loss, as sampling weights per scene."""
    model.eval()
    weights = []
    with torch.no_grad():
        for ds in datasets:
            per_scene = []
            for i, scene in enumerate(ds.scenes):
                n = len(scene.gs_frames) - cfg.future + 1
                losses = np.array([float(batch_loss(model, [ds.sample(i, s)], cfg)[0]) for s in range(n)])
                per_scene.append(np.maximum(losses, 1e-8))
            weights.append(per_scene)
    model.train()
    return weights


def _parse_overrides(pairs: list[str]) -> dict:
    out = {}
    for pair in pairs:
        if "=" not in pair:
            raise ValueError(f"--set: expected key=value, got {pair!r}")
        key, value = pair.split("=", 1)
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def config_from_args(preset: str, config_file: Path | None, overrides: list[str], data: str | None) -> TrainConfig:
    if preset not in PRESETS:
        raise ValueError(f"--preset: expected one of {sorted(PRESETS)}, got {preset!r}")
    values = dict(PRESETS[preset])
    if config_file is not None:
        values.update(json.loads(Path(config_file).read_text()))
    values.update(_parse_overrides(overrides))
    if data is not None:
        values["data"] = data
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = set(values) - known
    if unknown:
        raise ValueError(f"config: unknown TrainConfig fields {sorted(unknown)}")
    for key in ("scenarios", "milestones"):
        if key in values:
            values[key] = tuple(values[key])
    return TrainConfig(**values)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="quick", help="quick (CPU-sized, default) or paper")
    p.add_argument("--config", type=Path, default=None, help="JSON file of TrainConfig fields")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a TrainConfig field")
    p.add_argument("--data", default=None, help="dataset root in the scene layout (default: embedded data)")
    p.add_argument("--run", type=Path, default=Path("runs") / "quick", help="run folder")
    p.add_argument("--resume", action="store_true", help="continue the run folder's checkpoint")
    a = p.parse_args(argv)
    cfg = config_from_args(a.preset, a.config, a.set, a.data)
    train(cfg, a.run, resume=a.resume)


if __name__ == "__main__":
    main()
