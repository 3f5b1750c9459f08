"""python -m warpgs.train: train the dynamics model by K-step rollouts (paper Sec. 3.6).

    python -m warpgs.train                                   # quick preset on the embedded default data
    python -m warpgs.train --preset paper --data /data/gs_physics --run runs/paper
    python -m warpgs.train --set epochs=10 --set batch_size=2 --resume --run runs/quick
    torchrun --nproc_per_node=2 -m warpgs.train --preset paper --data /data/gs_physics --run-dir runs/paper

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
from .checks import trusted_values
from .checkpoint import config_hash, digest, load_checkpoint, save_checkpoint
from .data import Sample, SceneDataset, default_dataset_root
from .distributed import World, init_world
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
    device: str = "auto"  # "auto" (CUDA if available), "cpu" or "cuda"; under torchrun each rank takes cuda:LOCAL_RANK
    max_bad_steps: int = 5  # stop after this many steps in a row with a non-finite loss or gradient
    model: dict = field(default_factory=dict)  # ModelConfig fields


PRESETS = {
    # quick: CPU-sized. With positions in metres the Huber term is ~1e-4 of the rendering term at
    # lambda_pos=1; 100 makes the two comparable (measured: it then beats constant velocity on CD and delta_avg).
    "quick": dict(batch_size=4, epochs=5, samples_per_scene=4, hard_example_mining=False,
                  rotation_augmentation=True, lambda_pos=100.0),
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
    device = g.device
    positions = torch.cat([s.positions for s in samples], dim=1)
    quats = torch.cat([s.quats for s in samples], dim=1)
    cams = Cameras.cat([s.cameras for s in samples])
    per_scene = len(samples[0].cameras)
    camera_scenes = torch.arange(len(samples), device=device).repeat_interleave(per_scene)
    images = torch.cat([s.images for s in samples], dim=1)  # (K, B*C, H, W, 3)
    scene = g.scene_ids()
    counts = g.scene_offsets.diff().float()
    history, q = list(positions[:3]), quats[2]
    total = torch.zeros(len(samples), device=device)
    for k in range(cfg.future):
        x, q = model(torch.stack(history[-3:]), q, g.object_ids, g.offsets)
        history.append(x)
        with trusted_values():  # the model's own outputs; a NaN shows in the loss, which the loop checks
            out = render(g.replace(means=x, quats=q), cams, camera_scenes=camera_scenes)
        l1 = (out.rgb - images[k]).abs().flatten(1).mean(1).reshape(len(samples), per_scene).mean(1)
        huber = torch.nn.functional.huber_loss(x, positions[3 + k], delta=cfg.huber_delta, reduction="none").mean(1)
        pos = torch.zeros(len(samples), device=device).index_add(0, scene, huber) / counts
        total = total + cfg.lambda_rend * l1 + cfg.lambda_pos * pos
    return total / cfg.future


class _SummedLoss(torch.nn.Module):
    """The summed loss of a list of samples, as one module call (what DDP wraps).

    A rank with no samples in a step still returns a loss tied to every parameter
    (times zero) so that the gradient all-reduce sees every rank.
    """

    def __init__(self, model: DynamicsModel, cfg: TrainConfig):
        super().__init__()
        self.model, self.cfg = model, cfg

    def forward(self, samples: list[Sample]) -> torch.Tensor:
        if not samples:
            return sum(p.sum() for p in self.model.parameters()) * 0.0
        return batch_loss(self.model, samples, self.cfg).sum()


def _sample_to(s: Sample, device: torch.device) -> Sample:
    return dataclasses.replace(s, gaussians=s.gaussians.to(device), positions=s.positions.to(device),
                               quats=s.quats.to(device), images=s.images.to(device), labels=s.labels.to(device),
                               cameras=s.cameras.to(device))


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


def _finite_gradients(model: torch.nn.Module) -> bool:
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    return bool(torch.stack([torch.isfinite(g).all() for g in grads]).all()) if grads else True


def _resumable_config(resolved: dict) -> dict:
    """The fields a resumed run must share with the run that wrote the checkpoint (not epochs or device)."""
    return json.loads(json.dumps({k: v for k, v in resolved.items() if k not in ("epochs", "device")}))


def train(cfg: TrainConfig, run_dir: Path, resume: bool = False, stop_after_steps: int | None = None,
          progress: bool = True) -> DynamicsModel:
    """Train (or resume) into ``run_dir``; returns the model. ``stop_after_steps`` interrupts (for tests).

    Under torchrun every rank trains on its share of each global batch of ``batch_size``
    windows (gradients averaged by DDP), and only rank 0 writes into ``run_dir``.
    """
    world = init_world(cfg.device)
    device = world.device
    main_rank = world.is_main
    run_dir = Path(run_dir)
    progress = progress and main_rank
    if cfg.batch_size < world.size:
        raise ValueError(f"batch_size: {cfg.batch_size} is smaller than the {world.size} processes; "
                         f"the global batch must give every rank at least one window")
    if not main_rank:
        world.barrier()  # rank 0 builds the default dataset (if missing) first
    root = Path(cfg.data) if cfg.data else default_dataset_root(progress=progress)
    if main_rank:
        run_dir.mkdir(parents=True, exist_ok=True)
        world.barrier()
    resolved = {**dataclasses.asdict(cfg), "data": str(root)}
    resumable = _resumable_config(resolved)
    config_digest = config_hash(resumable)
    ckpt_path = run_dir / "checkpoint.pt"
    if resume and (run_dir / "config.json").exists():
        saved = _resumable_config(json.loads((run_dir / "config.json").read_text()))
        differing = sorted(k for k in set(saved) | set(resumable) if saved.get(k) != resumable.get(k))
        if differing:
            raise ValueError(f"--resume: {run_dir / 'config.json'} differs from this run's configuration in {differing}")
    if main_rank:
        with atomic_write(run_dir / "config.json") as tmp:
            tmp.write_text(json.dumps(resolved, indent=1))
    torch.manual_seed(cfg.seed)
    random.seed(cfg.seed)
    np.random.seed(cfg.seed)
    datasets = [SceneDataset(root, s, "train", cfg.future, cfg.id_mode) for s in cfg.scenarios]
    model = DynamicsModel(ModelConfig(**cfg.model)).to(device)
    loss_module = _SummedLoss(model, cfg)
    if world.distributed:
        from torch.nn.parallel import DistributedDataParallel

        loss_module = DistributedDataParallel(loss_module, device_ids=[device.index] if device.type == "cuda" else None)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    milestones = sorted({max(1, round(f * cfg.epochs)) for f in cfg.milestones})
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=milestones, gamma=0.1)
    weights = [[np.ones(len(sc.gs_frames) - cfg.future + 1) for sc in ds.scenes] for ds in datasets]
    start_epoch, step, bad_in_a_row, skipped = 0, 0, 0, 0
    if resume and ckpt_path.exists():
        ckpt = load_checkpoint(ckpt_path, config_digest)
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        weights = [[np.asarray(w) for w in per_ds] for per_ds in ckpt["weights"]]
        start_epoch, step, skipped = ckpt["epoch"], ckpt["step"], ckpt.get("skipped_steps", 0)
        _set_rng_state(ckpt["rng"])
    log = run_dir / "metrics.jsonl"

    def write_log(record: dict) -> None:
        if main_rank:
            with open(log, "a") as f:
                f.write(json.dumps(record) + "\n")

    board = None
    if main_rank:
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
            angles = epoch_rng.uniform(0, 2 * math.pi, len(windows)) if cfg.rotation_augmentation else None
            mine = world.shard(list(range(len(windows))))
            samples = [datasets[d][int(windows[i])] for i in mine]
            if angles is not None:
                samples = [_rotate_sample(s, float(angles[i])) for s, i in zip(samples, mine)]
            samples = [_sample_to(s, device) for s in samples]
            # Each rank's sum over its windows, scaled so DDP's average over ranks is the global mean.
            loss = loss_module(samples) * (world.size / len(windows))
            opt.zero_grad()
            loss.backward()
            global_loss = float(world.all_reduce_sum(loss.detach()) / world.size)
            step += 1
            if not (math.isfinite(global_loss) and _finite_gradients(model)):
                # Gradients are identical on every rank after the all-reduce, so all ranks skip together.
                opt.zero_grad()
                bad_in_a_row += 1
                skipped += 1
                write_log({"epoch": epoch, "step": step, "loss": None, "skipped": "non-finite loss or gradient"})
                if bad_in_a_row >= cfg.max_bad_steps:
                    if board is not None:
                        board.close()
                    kept = f"the last good checkpoint {ckpt_path} is intact" if ckpt_path.exists() else \
                        "no checkpoint had been written yet"
                    raise RuntimeError(f"training stopped at step {step}: {bad_in_a_row} steps in a row had a "
                                       f"non-finite loss or gradient (max_bad_steps={cfg.max_bad_steps}); {kept}")
                continue
            bad_in_a_row = 0
            opt.step()
            bar.set_postfix(loss=f"{global_loss:.4f}")
            if board is not None:
                board.add_scalar("train/loss", global_loss, step)
                board.add_scalar("train/lr", opt.param_groups[0]["lr"], step)
            write_log({"epoch": epoch, "step": step, "loss": global_loss, "time": time.time()})
            if stop_after_steps is not None and step >= stop_after_steps:
                if board is not None:
                    board.close()
                return model
        sched.step()
        if cfg.hard_example_mining:
            weights = _score_windows(model, datasets, cfg, world)
        digests = world.gather(digest(model.state_dict()))
        if len(set(digests)) != 1:
            raise RuntimeError(f"ranks hold different parameters after epoch {epoch + 1}: {digests}")
        write_log({"epoch": epoch, "step": step, "event": "epoch_end", "rank_parameter_digests": digests,
                   "skipped_steps": skipped})
        if main_rank:
            save_checkpoint(ckpt_path, {"model": model.state_dict(), "optimizer": opt.state_dict(),
                                        "scheduler": sched.state_dict(),
                                        "weights": [[w.tolist() for w in per_ds] for per_ds in weights],
                                        "epoch": epoch + 1, "step": step, "skipped_steps": skipped,
                                        "rng": _rng_state()}, config_digest)
    if board is not None:
        board.close()
    if main_rank:
        model.save(run_dir / "model.pt")
        if cfg.evaluate:
            from .evaluate import evaluate_run

            print(evaluate_run(run_dir, root, progress=progress, device=device))
    world.barrier()
    return model


def _score_windows(model: DynamicsModel, datasets, cfg: TrainConfig, world: World) -> list:
    """Hard-example mining: every window's loss, as sampling weights per scene (windows shared out over ranks)."""
    model.eval()
    weights = []
    with torch.no_grad():
        for ds in datasets:
            sizes = [len(scene.gs_frames) - cfg.future + 1 for scene in ds.scenes]
            flat = torch.zeros(sum(sizes), dtype=torch.float64)
            windows = [(i, s) for i, n in enumerate(sizes) for s in range(n)]
            for j in world.shard(list(range(len(windows)))):
                sample = _sample_to(ds.sample(*windows[j]), world.device)
                flat[j] = float(batch_loss(model, [sample], cfg)[0])
            flat = world.all_reduce_sum(flat).numpy()
            weights.append([np.maximum(part, 1e-8) for part in np.split(flat, np.cumsum(sizes)[:-1])])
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
    p.add_argument("--run-dir", "--run", dest="run", type=Path, default=Path("runs") / "quick",
                   help="run folder (under torchrun spell it --run-dir: torchrun takes --run for its --run-path)")
    p.add_argument("--resume", action="store_true", help="continue the run folder's checkpoint")
    a = p.parse_args(argv)
    cfg = config_from_args(a.preset, a.config, a.set, a.data)
    train(cfg, a.run, resume=a.resume)


if __name__ == "__main__":
    main()
