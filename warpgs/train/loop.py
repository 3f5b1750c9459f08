"""python -m warpgs.train: train the dynamics model by K-step rollouts (paper Sec. 3.6).

    python -m warpgs.train                                   # quick preset on the embedded default data
    python -m warpgs.train --preset paper --data /data/gs_physics --run runs/paper
    python -m warpgs.train --set epochs=10 --set batch_size=2 --resume --run runs/quick
    python -m warpgs.train --preset paper --scenario bowling --run runs/b --resume --stop-after-minutes 8
    torchrun --nproc_per_node=2 -m warpgs.train --preset paper --data /data/gs_physics --run-dir runs/paper

From three input frames the model predicts K frames autoregressively; the loss
is (1/BK) sum (lambda_rend L1(render, image) + lambda_pos Huber(pred, pseudo label)),
rendered over every camera of the frame. Adam with two x0.1 steps; an epoch
samples each scene ``samples_per_scene`` times, uniformly or by hard-example
mining (after each epoch every window is scored and sampled in proportion to
its loss). The run folder holds the resolved config, a checkpoint written
atomically after every epoch and at a ``--stop-after-minutes`` stop
(``--resume`` continues from it exactly, mid-epoch too), a
metrics log (metrics.jsonl and TensorBoard), the final model and its evaluation.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import random
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..baselines import REFERENCE_PREDICTORS
from ..core.cameras import Cameras
from ..core.gaussians import Gaussians
from ..core.render import render
from ..data import Sample, SceneDataset, default_dataset_root
from ..eval import EVAL_MIN_GS_FRAMES, evaluate_predictor, evaluate_run
from ..formats.checkpoint import config_hash, digest, load_checkpoint, save_checkpoint
from ..model import DynamicsModel, ModelConfig, rollout
from ..model.rotations import quat_multiply
from ..utils.atomic import atomic_write
from ..utils.checks import trusted_values
from ..utils.distributed import World, init_world
from ..utils.typed_config import build, merge, parse_override

__all__ = ["TrainConfig", "OptimizerConfig", "LossConfig", "PRESETS", "train", "batch_loss", "position_loss",
           "lr_factor", "plot_learning_curve"]


@dataclass(kw_only=True)
class OptimizerConfig:
    """Optimiser and learning-rate schedule (defaults: the released code's).

    name: "adamw" (released, with ``weight_decay`` 0) or "adam" (warpgs's earlier choice).
    warmup_epochs: the lr rises linearly over this many epochs' optimizer steps, from 1/steps to 1.
    milestones: fractions of the epochs after which the lr is multiplied by 0.1 (released:
        epochs 25 and 47 of 50 = 0.5, 0.94; warpgs's earlier 0.6, 0.85).
    """

    name: str = "adamw"
    lr: float = 1e-3
    weight_decay: float = 0.0
    warmup_epochs: float = 2.0
    milestones: tuple[float, ...] = (0.5, 0.94)

    def __post_init__(self) -> None:
        if self.name not in ("adamw", "adam"):
            raise ValueError(f"optimizer.name: expected 'adamw' or 'adam', got {self.name!r}")
        if not self.lr > 0 or self.weight_decay < 0 or self.warmup_epochs < 0:
            raise ValueError("optimizer: expected lr > 0, weight_decay >= 0 and warmup_epochs >= 0")
        if not all(0 < f <= 1 for f in self.milestones):
            raise ValueError(f"optimizer.milestones: expected fractions in (0, 1], got {self.milestones}")


@dataclass(kw_only=True)
class LossConfig:
    """The loss: lambda_rend L1(render, image) + lambda_pos Huber(pred, pseudo label) per predicted frame.

    The Huber term (defaults: the released code's) is taken on positions times ``position_scale``
    with ``huber_delta`` in those scaled units, summed over x, y, z (``position_sum_xyz``; False:
    the mean) and averaged over each scene's Gaussians. Released: scale 10, delta 0.5, sum, 1 vs 3
    for L1; in metres that is 300 times warpgs's earlier Huber (scale 1, delta 0.05 m, mean).
    """

    lambda_rend: float = 3.0
    lambda_pos: float = 1.0
    position_scale: float = 10.0
    huber_delta: float = 0.5
    position_sum_xyz: bool = True

    def __post_init__(self) -> None:
        if self.lambda_rend < 0 or self.lambda_pos < 0 or not self.position_scale > 0 or not self.huber_delta > 0:
            raise ValueError("loss: expected lambda_rend, lambda_pos >= 0 and position_scale, huber_delta > 0")


@dataclass(kw_only=True)
class TrainConfig:
    """Training configuration; ``data=None`` means the embedded default dataset.

    validation_scenes: training scenes per scenario (the last ones) held back and evaluated
        after every epoch (CD, delta_avg into metrics.jsonl and the learning-curve plot).
    """

    data: str | None = None
    scenarios: tuple[str, ...] = ("bowling", "cube_stacks")
    future: int = 3  # K
    batch_size: int = 12
    epochs: int = 50
    samples_per_scene: int = 10
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    hard_example_mining: bool = True
    rotation_augmentation: bool = True
    id_mode: str = "vote"
    validation_scenes: int = 0
    train_scenes: int | None = None  # train on the first N usable scenes per scenario (None: all; the scaling curve)
    loader_workers: int = 0  # processes reading windows ahead of the training loop (0: the loop reads them)
    views_per_step: int | None = None  # cameras rendered per training window, drawn at random (None: all)
    include_excluded: bool = False  # also train on the scene numbers the paper excluded from the release
    seed: int = 0
    evaluate: bool = True
    device: str = "auto"  # "auto" (CUDA if available), "cpu" or "cuda"; under torchrun each rank takes cuda:LOCAL_RANK
    max_bad_steps: int = 5  # stop after this many steps in a row with a non-finite loss or gradient
    model: ModelConfig = field(default_factory=ModelConfig)

    def __post_init__(self) -> None:
        for name in ("future", "batch_size", "epochs", "samples_per_scene", "max_bad_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected an int >= 1, got {getattr(self, name)}")
        if self.views_per_step is not None and self.views_per_step < 1:
            raise ValueError(f"views_per_step: expected None (all cameras) or an int >= 1, got {self.views_per_step}")
        if self.loader_workers < 0:
            raise ValueError(f"loader_workers: expected an int >= 0, got {self.loader_workers}")
        if self.train_scenes is not None and self.train_scenes < 1:
            raise ValueError(f"train_scenes: expected None (all) or an int >= 1, got {self.train_scenes}")
        if self.validation_scenes < 0:
            raise ValueError(f"validation_scenes: expected >= 0, got {self.validation_scenes}")
        if not self.scenarios:
            raise ValueError("scenarios: expected at least one scenario")
        if self.id_mode not in ("vote", "soft"):
            raise ValueError(f"id_mode: expected 'vote' or 'soft', got {self.id_mode!r}")


# Presets are TrainConfig overrides (nested mappings); TrainConfig's own defaults are the released code's.
PRESETS = {
    # quick: CPU-sized (README's first command), both scenarios in one run (reported per scenario), on the
    # position loss alone: on 2 cores the rendering term costs a quarter more per step and, measured over the
    # same 192 steps, gave a weaker model on cube stacks (docs/architecture.md, "The default CPU run").
    "quick": dict(batch_size=4, epochs=8, samples_per_scene=8, hard_example_mining=False, validation_scenes=1,
                  loss=dict(lambda_rend=0.0), optimizer=dict(warmup_epochs=0.5, milestones=(0.6, 0.85))),
    # paper: one scenario per run (--scenario), the released objective, schedule and augmentation.
    "paper": dict(batch_size=12, epochs=50, samples_per_scene=10, hard_example_mining=True, validation_scenes=2,
                  loader_workers=8,
                  model=ModelConfig.paper().to_dict()),
}
PER_SCENARIO_PRESETS = ("paper",)  # presets that train one scenario per run, as the paper's tables are per scenario


def _some_views(s: Sample, views: list[int]) -> Sample:
    """A sample seen by some of its cameras only (the released code's ``view_num``)."""
    return dataclasses.replace(s, cameras=s.cameras[views], images=None if s.images is None else s.images[:, views],
                               labels=None if s.labels is None else s.labels[:, views])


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
        images = torch.cat([s.images for s in samples], dim=1)  # (K, B*C, H, W, 3)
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
                               quats=s.quats.to(device),
                               images=None if s.images is None else s.images.to(device),
                               labels=None if s.labels is None else s.labels.to(device),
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
    for i, n in enumerate(ds.window_counts):
        p = weights[i] / weights[i].sum()
        plan += list(offset + rng.choice(n, size=cfg.samples_per_scene, p=p))
        offset += n
    rng.shuffle(plan)
    return plan


def _batch_draws(epoch_rng: np.random.Generator, batch: tuple, cfg: TrainConfig, max_cameras: list[int]):
    """A batch's augmentation draws from the epoch's generator: rotation angles and view keys (None when off),
    drawn for every window of the global batch, so that all ranks (and a resumed run) draw alike."""
    d, windows = batch
    angles = epoch_rng.uniform(0, 2 * math.pi, len(windows)) if cfg.rotation_augmentation else None
    keys = epoch_rng.random((len(windows), max_cameras[d])) if cfg.views_per_step is not None else None
    return angles, keys


def _finite_gradients(model: torch.nn.Module) -> bool:
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    return bool(torch.stack([torch.isfinite(g).all() for g in grads]).all()) if grads else True


def _resumable_config(resolved: dict) -> dict:
    """The fields a resumed run must share with the run that wrote the checkpoint (not epochs or device)."""
    return json.loads(json.dumps({k: v for k, v in resolved.items() if k not in ("epochs", "device")}))


def lr_factor(step: int, steps_per_epoch: int, epochs: int, opt: OptimizerConfig) -> float:
    """The lr multiplier of optimizer step ``step`` (0-based): a linear warm-up from 1/W to 1 over the
    first W = warmup_epochs x steps_per_epoch steps, times 0.1 for every milestone epoch passed."""
    warmup = round(opt.warmup_epochs * steps_per_epoch)
    factor = 1.0 if warmup < 1 else 1 / warmup + (1 - 1 / warmup) * min(step, warmup) / warmup
    epoch = step // steps_per_epoch
    passed = sum(epoch >= m for m in sorted({max(1, round(f * epochs)) for f in opt.milestones}))
    return factor * 0.1 ** passed


def _steps_per_epoch(datasets: list[SceneDataset], cfg: TrainConfig) -> int:
    return sum(math.ceil(len(ds.scenes) * cfg.samples_per_scene / cfg.batch_size) for ds in datasets)


def _optimizer(model: torch.nn.Module, cfg: TrainConfig, steps_per_epoch: int):
    o = cfg.optimizer
    kind = torch.optim.AdamW if o.name == "adamw" else torch.optim.Adam
    opt = kind(model.parameters(), lr=o.lr, weight_decay=o.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: lr_factor(step, steps_per_epoch, cfg.epochs, o))
    return opt, sched


def _datasets(root: Path, cfg: TrainConfig, verbose: bool) -> tuple[list[SceneDataset], list[SceneDataset | None]]:
    """Per scenario the training windows and, with ``validation_scenes``, the held-back scenes."""
    train_sets, val_sets = [], []
    for scenario in cfg.scenarios:
        ds = SceneDataset(root, scenario, "train", cfg.future, cfg.id_mode, include_excluded=cfg.include_excluded,
                          verbose=verbose, images=cfg.loss.lambda_rend > 0, labels=False)
        v = cfg.validation_scenes
        if v and len(ds.scenes) <= v:
            raise ValueError(f"validation_scenes: {root / scenario / 'train'} has {len(ds.scenes)} usable scenes; "
                             f"holding back {v} would leave none to train on")
        n, val = len(ds.scenes), None
        if v:
            val = ds.subset(range(n - v, n), min_gs_frames=EVAL_MIN_GS_FRAMES)
            n -= v
        if cfg.train_scenes is not None:
            if cfg.train_scenes > n:
                raise ValueError(f"train_scenes: {root / scenario / 'train'} has {n} training scenes"
                                 f"{f' after holding back {v}' if v else ''}, fewer than {cfg.train_scenes}")
            n = cfg.train_scenes
        if n < len(ds.scenes):
            ds = ds.subset(range(n))
        train_sets.append(ds)
        val_sets.append(val)
    return train_sets, val_sets


RUN_OUTPUTS = ("checkpoint.pt", "metrics.jsonl", "model.pt", "eval.md", "eval.json", "learning_curve.png")


def _claim_run_folder(run_dir: Path, resume: bool, overwrite: bool, writer: bool) -> None:
    """Refuse to start a new run over a run folder's checkpoint unless told to resume or overwrite; with
    ``overwrite``, the ``writer`` (rank 0) removes the earlier run's outputs."""
    if (run_dir / "checkpoint.pt").exists() and not (resume or overwrite):
        raise ValueError(f"--run: {run_dir} holds a checkpoint; pass --resume to continue it or --overwrite to "
                         f"start again in this folder (its checkpoint, model, metrics and evaluation are replaced)")
    if overwrite and writer:
        for name in RUN_OUTPUTS:
            (run_dir / name).unlink(missing_ok=True)
        shutil.rmtree(run_dir / "tensorboard", ignore_errors=True)


def _metrics_up_to(log: Path, step: int) -> None:
    """Keep only the records of steps <= ``step`` (what the checkpoint holds), so a resumed run repeats none."""
    if not log.exists():
        return
    kept = [line for line in log.read_text().splitlines() if line.strip() and json.loads(line).get("step", 0) <= step]
    with atomic_write(log) as tmp:
        tmp.write_text("".join(line + "\n" for line in kept))


def _validation_scores(predict, val_sets: list, cfg: TrainConfig, device) -> dict:
    """{scenario: {"CD", "delta_avg"}} of ``predict`` on the held-back scenes of every scenario that has them."""
    out = {}
    for scenario, ds in zip(cfg.scenarios, val_sets):
        if ds is not None:
            m = evaluate_predictor(predict, ds, device=device, images=False)
            out[scenario] = {"CD": m["CD"], "delta_avg": m["delta_avg"]}
    return out


def _validate(model: DynamicsModel, val_sets: list, cfg: TrainConfig, device) -> dict:
    """The model's validation scores (its rollouts in eval mode)."""
    model.eval()
    out = _validation_scores(lambda x, q, i, k: rollout(model, x, q, i, k), val_sets, cfg, device)
    model.train()
    return out


def _reference_validation(val_sets: list, cfg: TrainConfig, device) -> dict:
    """{scenario: {predictor: scores}} of the reference predictors (horizontal lines of the plot)."""
    out: dict[str, dict] = {}
    for name, fn in REFERENCE_PREDICTORS.items():
        for scenario, scores in _validation_scores(fn, val_sets, cfg, device).items():
            out.setdefault(scenario, {})[name] = scores
    return out


def plot_learning_curve(run_dir: Path) -> Path | None:
    """learning_curve.png from metrics.jsonl: train loss per epoch, validation CD and delta_avg per epoch
    per scenario, the reference predictors as horizontal lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    losses: dict[int, list] = {}
    for r in records:
        if r.get("loss") is not None and "event" not in r:
            losses.setdefault(r["epoch"], []).append(r["loss"])
    validation = [r for r in records if r.get("event") == "validation"]
    references = next((r["references"] for r in records if r.get("event") == "reference_validation"), {})
    if not losses:
        return None
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    epochs = sorted(losses)
    axes[0].plot([e + 1 for e in epochs], [float(np.mean(losses[e])) for e in epochs], marker="o")
    axes[0].set(xlabel="epoch", ylabel="train loss (epoch mean)", yscale="log")
    for ax, key, label in ((axes[1], "CD", "validation CD [cm] ↓"), (axes[2], "delta_avg", "validation δ_avg [%] ↑")):
        for i, scenario in enumerate(sorted({s for r in validation for s in r["scenarios"]})):
            colour = f"C{i}"
            xs = [r["epoch"] + 1 for r in validation if scenario in r["scenarios"]]
            ax.plot(xs, [r["scenarios"][scenario][key] for r in validation if scenario in r["scenarios"]],
                    marker="o", color=colour, label=f"{scenario}: warpgs")
            for j, (name, m) in enumerate(references.get(scenario, {}).items()):
                ax.axhline(m[key], color=colour, linestyle=("--", ":", "-.")[j % 3], linewidth=1,
                           label=f"{scenario}: {name}")
        ax.set(xlabel="epoch", ylabel=label)
    axes[2].legend(fontsize=6, loc="best")
    fig.tight_layout()
    path = run_dir / "learning_curve.png"
    with atomic_write(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return path


def train(cfg: TrainConfig, run_dir: Path, resume: bool = False, stop_after_steps: int | None = None,
          progress: bool = True, overwrite: bool = False, stop_after_minutes: float | None = None) -> DynamicsModel:
    """Train (or resume) into ``run_dir``; returns the model. ``stop_after_steps`` interrupts (for tests).

    ``stop_after_minutes``: after the first optimizer step past this wall-clock budget, write a checkpoint
    in the middle of the epoch and return (``resume=True`` goes on from the next batch, as if never
    stopped): a run split over time-limited jobs. The final model and evaluation come only with the
    last epoch.

    Everything is checked (configuration, data, the run folder) before anything is written. Under
    torchrun every rank trains on its share of each global batch of ``batch_size`` windows
    (gradients averaged by DDP), and only rank 0 writes into ``run_dir``.
    """
    if stop_after_minutes is not None and not stop_after_minutes > 0:
        raise ValueError(f"stop_after_minutes: expected a number of minutes > 0, got {stop_after_minutes!r}")
    deadline = None if stop_after_minutes is None else time.monotonic() + 60.0 * stop_after_minutes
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
        world.barrier()
    resolved = {**dataclasses.asdict(cfg), "data": str(root)}
    resumable = _resumable_config(resolved)
    config_digest = config_hash(resumable)
    ckpt_path = run_dir / "checkpoint.pt"
    if resume and (run_dir / "config.json").exists():
        saved = _resumable_config(json.loads((run_dir / "config.json").read_text()))
        differing = sorted(k for k in set(saved) | set(resumable) if saved.get(k) != resumable.get(k))
        if differing:
            raise ValueError(f"--resume: {run_dir / 'config.json'} differs from this run's configuration "
                             f"in {differing}")
    _claim_run_folder(run_dir, resume, overwrite, writer=main_rank)
    datasets, val_sets = _datasets(root, cfg, verbose=main_rank)
    validating = any(v is not None for v in val_sets)
    max_cameras = [max(len(scene.cameras) for scene in ds.scenes) for ds in datasets]
    fewest_cameras = min(min(len(sc.cameras) for sc in ds.scenes) for ds in datasets)
    if cfg.views_per_step is not None and cfg.views_per_step > fewest_cameras:
        raise ValueError(f"views_per_step: {cfg.views_per_step} is more than a training scene's cameras")
    torch.manual_seed(cfg.seed)
    random.seed(cfg.seed)
    np.random.seed(cfg.seed)
    model = DynamicsModel(cfg.model).to(device)
    loss_module = _SummedLoss(model, cfg)
    if world.distributed:
        from torch.nn.parallel import DistributedDataParallel

        loss_module = DistributedDataParallel(loss_module, device_ids=[device.index] if device.type == "cuda" else None)
    opt, sched = _optimizer(model, cfg, _steps_per_epoch(datasets, cfg))
    weights = [[np.ones(n) for n in ds.window_counts] for ds in datasets]
    start_epoch, start_batch, step, bad_in_a_row, skipped = 0, 0, 0, 0, 0
    if resume and ckpt_path.exists():
        ckpt = load_checkpoint(ckpt_path, config_digest)
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        weights = [[np.asarray(w) for w in per_ds] for per_ds in ckpt["weights"]]
        start_epoch, step, skipped = ckpt["epoch"], ckpt["step"], ckpt.get("skipped_steps", 0)
        start_batch = ckpt.get("batch", 0)  # > 0: the checkpoint was written in the middle of epoch start_epoch
        _set_rng_state(ckpt["rng"])

    def write_checkpoint(epoch: int, batch: int) -> None:
        """Everything the run needs to go on from batch ``batch`` of epoch ``epoch`` (0: its start)."""
        save_checkpoint(ckpt_path, {"model": model.state_dict(), "optimizer": opt.state_dict(),
                                    "scheduler": sched.state_dict(),
                                    "weights": [[w.tolist() for w in per_ds] for per_ds in weights],
                                    "epoch": epoch, "batch": batch, "step": step, "skipped_steps": skipped,
                                    "rng": _rng_state()}, config_digest)

    log = run_dir / "metrics.jsonl"
    if main_rank:  # everything checked: now the run folder is written
        run_dir.mkdir(parents=True, exist_ok=True)
        with atomic_write(run_dir / "config.json") as tmp:
            tmp.write_text(json.dumps(resolved, indent=1))
        _metrics_up_to(log, step)

    def write_log(record: dict) -> None:
        if main_rank:
            with open(log, "a") as f:
                f.write(json.dumps(record) + "\n")

    if main_rank and validating and step == 0:
        write_log({"step": 0, "event": "reference_validation",
                   "references": _reference_validation(val_sets, cfg, device)})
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
        first = start_batch if epoch == start_epoch else 0
        for b in order[:first]:  # batches done before the checkpoint: replay their draws, read nothing
            _batch_draws(epoch_rng, batches[b], cfg, max_cameras)
        shards = [world.shard(list(range(len(batches[b][1])))) for b in order]
        loader = _epoch_loader(datasets, [batches[b] for b in order[first:]], shards[first:], cfg.loader_workers)
        bar = tqdm(zip(range(first, len(order)), order[first:], shards[first:], loader), total=len(order),
                   initial=first, desc=f"epoch {epoch + 1}/{cfg.epochs}", disable=not progress)
        model.train()
        for k, b, mine, samples in bar:
            angles, keys = _batch_draws(epoch_rng, batches[b], cfg, max_cameras)
            if angles is not None:
                samples = [_rotate_sample(s, float(angles[i])) for s, i in zip(samples, mine)]
            if keys is not None:
                samples = [_some_views(s, sorted(np.argsort(keys[i][:len(s.cameras)])[:cfg.views_per_step].tolist()))
                           for s, i in zip(samples, mine)]
            samples = [_sample_to(s, device) for s in samples]
            # Each rank's sum over its windows, scaled so DDP's average over ranks is the global mean.
            loss = loss_module(samples) * (world.size / len(batches[b][1]))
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
                sched.step()
                continue
            bad_in_a_row = 0
            lr = opt.param_groups[0]["lr"]
            opt.step()
            sched.step()
            bar.set_postfix(loss=f"{global_loss:.4f}")
            if board is not None:
                board.add_scalar("train/loss", global_loss, step)
                board.add_scalar("train/lr", lr, step)
            write_log({"epoch": epoch, "step": step, "loss": global_loss, "lr": lr, "time": time.time()})
            if stop_after_steps is not None and step >= stop_after_steps:
                if board is not None:
                    board.close()
                return model
            # Every rank stops after the same step: the first at which any rank is past the deadline.
            if deadline is not None and k + 1 < len(order) and \
                    float(world.all_reduce_sum(torch.tensor(float(time.monotonic() > deadline)))) > 0:
                if main_rank:
                    write_checkpoint(epoch, k + 1)
                    write_log({"epoch": epoch, "step": step, "event": "stopped", "batch": k + 1,
                               "reason": f"stop_after_minutes={stop_after_minutes}"})
                if progress:
                    bar.close()
                    print(f"stopped after {stop_after_minutes:g} minutes at step {step} (epoch {epoch + 1}, "
                          f"batch {k + 1}/{len(order)}); resume continues from {ckpt_path}")
                if board is not None:
                    board.close()
                world.barrier()
                return model
        if cfg.hard_example_mining:
            weights = _score_windows(model, datasets, cfg, world)
        digests = world.gather(digest(model.state_dict()))
        if len(set(digests)) != 1:
            raise RuntimeError(f"ranks hold different parameters after epoch {epoch + 1}: {digests}")
        write_log({"epoch": epoch, "step": step, "event": "epoch_end", "rank_parameter_digests": digests,
                   "skipped_steps": skipped})
        if main_rank:
            if validating:
                scores = _validate(model, val_sets, cfg, device)
                write_log({"epoch": epoch, "step": step, "event": "validation", "scenarios": scores})
                if progress:
                    print("validation: " + "; ".join(f"{s} CD {m['CD']:.2f} cm, δ_avg {m['delta_avg']:.1f} %"
                                                     for s, m in scores.items()))
                for s, m in scores.items():
                    board.add_scalar(f"validation/{s}/CD", m["CD"], epoch + 1)
                    board.add_scalar(f"validation/{s}/delta_avg", m["delta_avg"], epoch + 1)
                plot_learning_curve(run_dir)
            write_checkpoint(epoch + 1, 0)
    if board is not None:
        board.close()
    if main_rank:
        model.save(run_dir / "model.pt")
        if cfg.evaluate:
            print(evaluate_run(run_dir, root, progress=progress, device=device))
    world.barrier()
    return model


class _EpochWindows(torch.utils.data.Dataset):
    """Item k: this rank's samples of the epoch's k-th batch, in the order the training loop takes them."""

    def __init__(self, datasets: list[SceneDataset], batches: list, shards: list):
        self.datasets, self.batches, self.shards = datasets, batches, shards

    def __len__(self) -> int:
        return len(self.batches)

    def __getitem__(self, k: int) -> list[Sample]:
        d, windows = self.batches[k]
        return [self.datasets[d][int(windows[i])] for i in self.shards[k]]


def _as_is(samples: list[Sample]) -> list[Sample]:
    return samples


def _one_torch_thread(_worker: int) -> None:
    torch.set_num_threads(1)


def _epoch_loader(datasets, batches, shards, workers: int) -> torch.utils.data.DataLoader:
    """The epoch's samples, read by ``workers`` processes ahead of the loop (0: in the loop). Reading has
    no randomness, so the samples, and the run, are the same for any number of workers."""
    return torch.utils.data.DataLoader(_EpochWindows(datasets, batches, shards), batch_size=None, shuffle=False,
                                       num_workers=workers, collate_fn=_as_is, worker_init_fn=_one_torch_thread,
                                       prefetch_factor=4 if workers else None)


def _score_windows(model: DynamicsModel, datasets, cfg: TrainConfig, world: World) -> list:
    """Hard-example mining: every window's loss, as sampling weights per scene (windows shared out over ranks,
    scored ``batch_size`` at a time)."""
    model.eval()
    weights = []
    with torch.no_grad():
        for ds in datasets:
            sizes = ds.window_counts
            flat = torch.zeros(len(ds.windows), dtype=torch.float64)
            mine = world.shard(list(range(len(ds.windows))))
            groups = [mine[i:i + cfg.batch_size] for i in range(0, len(mine), cfg.batch_size)]
            loader = _epoch_loader([ds], [(0, group) for group in groups], [list(range(len(g))) for g in groups],
                                   cfg.loader_workers)
            for group, samples in zip(groups, loader):
                losses = batch_loss(model, [_sample_to(s, world.device) for s in samples], cfg)
                flat[group] = losses.double().cpu()
            flat = world.all_reduce_sum(flat).numpy()
            weights.append([np.maximum(part, 1e-8) for part in np.split(flat, np.cumsum(sizes)[:-1])])
    model.train()
    return weights


def config_from_args(preset: str, config_file: Path | None, overrides: list[str], data: str | None,
                     scenario: str | None = None) -> TrainConfig:
    """The TrainConfig of a preset, then a JSON file of (nested) fields, then ``--set a.b=c`` overrides."""
    if preset not in PRESETS:
        raise ValueError(f"--preset: expected one of {sorted(PRESETS)}, got {preset!r}")
    values = dict(PRESETS[preset])
    if config_file is not None:
        try:
            loaded = json.loads(Path(config_file).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"--config: {config_file}: not a readable JSON file ({e})") from e
        if not isinstance(loaded, dict):
            raise ValueError(f"--config: {config_file}: expected a JSON object of TrainConfig fields")
        values = merge(values, loaded)
    for pair in overrides:
        values = merge(values, parse_override(TrainConfig, pair))
    if data is not None:
        values["data"] = data
    if scenario is not None:
        values["scenarios"] = (scenario,)
    elif preset in PER_SCENARIO_PRESETS and len(values.get("scenarios", ())) != 1:
        raise ValueError(f"--scenario: the {preset} preset trains one scenario per run, as the paper does; "
                         f"pass --scenario bowling or --scenario cube_stacks")
    return build(TrainConfig, values)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="quick", help="quick (CPU-sized, default) or paper (one scenario per run)")
    p.add_argument("--scenario", default=None, help="train on this scenario only (bowling, cube_stacks)")
    p.add_argument("--config", type=Path, default=None, help="JSON file of TrainConfig fields (nested mappings)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a TrainConfig field, nested with dots: --set optimizer.lr=3e-4 --set model.k=8")
    p.add_argument("--data", default=None, help="dataset root in the scene layout (default: embedded data)")
    p.add_argument("--run-dir", "--run", dest="run", type=Path, default=Path("runs") / "quick",
                   help="run folder (under torchrun spell it --run-dir: torchrun takes --run for its --run-path)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--resume", action="store_true", help="continue the run folder's checkpoint")
    group.add_argument("--overwrite", action="store_true", help="start again in a run folder that holds a checkpoint")
    p.add_argument("--stop-after-minutes", type=float, default=None, metavar="M",
                   help="checkpoint and stop after the first step past M minutes (--resume goes on from there)")
    p.add_argument("--debug", action="store_true", help="show the traceback of a configuration or data error")
    a = p.parse_args(argv)
    try:
        cfg = config_from_args(a.preset, a.config, a.set, a.data, a.scenario)
        train(cfg, a.run, resume=a.resume, overwrite=a.overwrite, stop_after_minutes=a.stop_after_minutes)
    except (ValueError, OSError) as e:  # bad configuration or data, a full disk: one line, not a traceback
        if a.debug:
            raise
        p.exit(2, f"{p.prog}: error: {e}\n")


if __name__ == "__main__":
    main()
