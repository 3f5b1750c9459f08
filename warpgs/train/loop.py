"""The training loop: train() and its helpers (the epoch's windows and their loader, the optimiser and
learning-rate schedule, checkpoints and resuming, hard-example mining, validation)."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import math
import os
import random
import shutil
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..baselines import REFERENCE_PREDICTORS
from ..data import Sample, SceneDataset, cross_dataset_root, default_dataset_root
from ..eval import EVAL_MIN_GS_FRAMES, evaluate_predictor, evaluate_run
from ..formats.checkpoint import config_hash, digest, load_checkpoint, save_checkpoint
from ..formats.metrics_log import read_records
from ..model import DynamicsModel, rollout
from ..utils.atomic import atomic_write
from ..utils.distributed import World, init_world
from ..utils.locks import hold_folder
from .config import OptimizerConfig, TrainConfig
from .curves import plot_learning_curve
from .loss import batch_loss, isolate_contact_group, rotate_sample, some_views

__all__ = ["train", "lr_factor", "deadline_after"]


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


def deadline_after(stop_after_minutes: float | None) -> float | None:
    """The ``time.monotonic()`` at which a budget of ``stop_after_minutes`` (> 0) from now ends; None: no budget."""
    if stop_after_minutes is None:
        return None
    if not stop_after_minutes > 0:
        raise ValueError(f"stop_after_minutes: expected a number of minutes > 0, got {stop_after_minutes!r}")
    return time.monotonic() + 60.0 * stop_after_minutes


def _batch_draws(epoch_rng: np.random.Generator, batch: tuple, cfg: TrainConfig, max_cameras: list[int]):
    """A batch's augmentation draws from the epoch's generator: contact-group draws (whether, which), rotation
    angles and view keys (None when off), drawn for every window of the global batch, so that all ranks (and
    a resumed run) draw alike."""
    d, windows = batch
    groups = epoch_rng.random((len(windows), 2)) if cfg.isolation > 0 else None
    angles = epoch_rng.uniform(0, 2 * math.pi, len(windows)) if cfg.rotation_augmentation else None
    keys = epoch_rng.random((len(windows), max_cameras[d])) if cfg.views_per_step is not None else None
    return groups, angles, keys


def _finite_gradients(model: torch.nn.Module) -> bool:
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    return bool(torch.stack([torch.isfinite(g).all() for g in grads]).all()) if grads else True


def _resumable_config(resolved: dict) -> dict:
    """The fields a resumed run must share with the run that wrote the checkpoint (not epochs or device)."""
    return json.loads(json.dumps({k: v for k, v in resolved.items() if k not in ("epochs", "device")}))


def _with_new_fields(saved: dict, current: dict, defaults: dict) -> dict:
    """``saved`` (a config.json written by an older tree) with the fields it lacks, at any depth, taken from
    ``current`` where ``current`` holds them at their default (``defaults``): a field a later tree added
    has a default that keeps the older behaviour, so a run begun before it resumes at that value."""
    filled = dict(saved)
    for key, value in current.items():
        default = defaults.get(key)
        if key not in saved:
            if key in defaults and value == default:
                filled[key] = value
        elif isinstance(value, dict) and isinstance(saved[key], dict):
            filled[key] = _with_new_fields(saved[key], value, default if isinstance(default, dict) else {})
    return filled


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
    """Keep only the records of steps <= ``step`` (what the checkpoint holds), so a resumed run repeats none
    (``read_records``: a last line cut short is dropped)."""
    if not log.exists():
        return
    kept = [json.dumps(r) for r in read_records(log) if r.get("step", 0) <= step]
    with atomic_write(log) as tmp:
        tmp.write_text("".join(line + "\n" for line in kept))


def _validation_scores(predict, val_sets: list, cfg: TrainConfig, device) -> dict:
    """{scenario: {"CD", "delta_avg", "diverged"}} of ``predict`` on the held-back scenes of every scenario that
    has them; "diverged" names the scenes whose rollout diverged (scored on its held frames, so the CD is huge)."""
    out = {}
    for scenario, ds in zip(cfg.scenarios, val_sets):
        if ds is not None:
            m = evaluate_predictor(predict, ds, device=device, images=False)
            out[scenario] = {"CD": m["CD"], "delta_avg": m["delta_avg"], "diverged": sorted(m["diverged"])}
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


def train(cfg: TrainConfig, run_dir: Path, resume: bool = False, stop_after_steps: int | None = None,
          progress: bool = True, overwrite: bool = False, stop_after_minutes: float | None = None) -> DynamicsModel:
    """Train (or resume) into ``run_dir``; returns the model. ``stop_after_steps`` interrupts (for tests).

    ``stop_after_minutes``: after the first optimizer step past this wall-clock budget, write a checkpoint
    in the middle of the epoch and return (``resume=True`` goes on from the next batch, as if never
    stopped): a run split over time-limited jobs. The final model and evaluation come only with the
    last epoch.

    The run folder is locked for the call (``utils.locks.hold_folder``: a second process is refused,
    naming the holder). Everything is checked (configuration, data, the run folder) before anything
    else is written. Under torchrun every rank trains on its share of each global batch of
    ``batch_size`` windows (gradients averaged by DDP), and only rank 0 writes into ``run_dir``.
    """
    deadline = deadline_after(stop_after_minutes)
    world = init_world(cfg.device)
    run_dir = Path(run_dir)
    with hold_folder(run_dir, "--run") if world.is_main else contextlib.nullcontext():  # rank 0 holds it
        return _train(cfg, run_dir, world, resume, overwrite, progress and world.is_main, deadline,
                      stop_after_steps=stop_after_steps, stop_after_minutes=stop_after_minutes)


def _train(cfg: TrainConfig, run_dir: Path, world: World, resume: bool, overwrite: bool, progress: bool,
           deadline: float | None, **stops) -> DynamicsModel:
    """:func:`train` once the run folder is held."""
    root, resolved, config_digest, checkpoint_digest = _check_run(cfg, run_dir, world, resume, overwrite, progress)
    datasets, val_sets = _datasets(root, cfg, verbose=world.is_main)
    validating = any(v is not None for v in val_sets)
    max_cameras = _max_cameras(datasets, cfg)
    run = _start_run(cfg, world, run_dir, config_digest, checkpoint_digest, datasets, resume, progress=progress,
                     deadline=deadline, **stops)
    if world.is_main:  # everything checked: now the run folder is written
        _open_run_folder(run_dir, resolved, run.step)
        if validating and run.step == 0:
            run.write_log({"step": 0, "event": "reference_validation",
                           "references": _reference_validation(val_sets, cfg, world.device)})
        from torch.utils.tensorboard import SummaryWriter

        run.board = SummaryWriter(str(run_dir / "tensorboard"))
    with contextlib.closing(_WindowReader(datasets, cfg.loader_workers, world.device)) as run.reader:
        for epoch in range(run.start_epoch, cfg.epochs):
            if _train_epoch(run, datasets, epoch, max_cameras):
                return run.model  # stopped before the epoch's end: stop_after_steps or the time budget
            _end_epoch(run, datasets, val_sets, epoch)
    run.close_board()
    if world.is_main:
        run.model.save(run_dir / "model.pt")
        if cfg.evaluate:
            print(evaluate_run(run_dir, root, progress=progress, device=world.device))
            cross = _cross_root(cfg, progress)
            if cross is not None:
                print(evaluate_run(run_dir, cross, progress=progress, device=world.device, out_dir=run_dir / "cross",
                                   split="cross-simulator split"))
    world.barrier()
    return run.model


def _cross_root(cfg: TrainConfig, progress: bool) -> Path | None:
    """The root of ``cfg.cross_data`` ("auto": the embedded cross-simulator split beside the embedded data)."""
    if cfg.cross_data == "auto":
        return None if cfg.data else cross_dataset_root(progress=progress)
    return None if cfg.cross_data is None else Path(cfg.cross_data)


@dataclasses.dataclass(eq=False)
class _Run:
    """A run in progress: what its checkpoint holds (model, optimiser, schedule, sampling weights, counters),
    where it writes (rank 0 only) and when it stops early."""

    cfg: TrainConfig
    world: World
    run_dir: Path
    config_digest: str
    model: DynamicsModel
    loss_module: torch.nn.Module  # _SummedLoss, DDP-wrapped under torchrun
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LambdaLR
    weights: list  # per dataset, per scene: every window's sampling weight (hard-example mining)
    progress: bool
    stop_after_steps: int | None
    stop_after_minutes: float | None
    deadline: float | None  # time.monotonic() at which stop_after_minutes ends
    start_epoch: int = 0
    start_batch: int = 0  # > 0: the checkpoint was written in the middle of epoch start_epoch
    step: int = 0
    skipped: int = 0
    bad_in_a_row: int = 0
    board: object | None = None  # TensorBoard's SummaryWriter (rank 0)
    reader: _WindowReader | None = None  # the loader workers, while the run trains

    @property
    def ckpt_path(self) -> Path:
        return self.run_dir / "checkpoint.pt"

    def write_checkpoint(self, epoch: int, batch: int) -> None:
        """Everything the run needs to go on from batch ``batch`` of epoch ``epoch`` (0: its start)."""
        save_checkpoint(self.ckpt_path, {"model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
                                         "scheduler": self.sched.state_dict(),
                                         "weights": [[w.tolist() for w in per_ds] for per_ds in self.weights],
                                         "epoch": epoch, "batch": batch, "step": self.step,
                                         "skipped_steps": self.skipped, "rng": _rng_state()}, self.config_digest)

    def write_log(self, record: dict) -> None:
        """Append ``record`` to metrics.jsonl (rank 0), stamped with the wall-clock ``time`` it was written
        (a step's own stamp kept): where a run's time went between its records, on any machine."""
        if self.world.is_main:
            with open(self.run_dir / "metrics.jsonl", "a") as f:
                f.write(json.dumps({"time": time.time(), **record}) + "\n")

    def close_board(self) -> None:
        if self.board is not None:
            self.board.close()


def _check_run(cfg: TrainConfig, run_dir: Path, world: World, resume: bool, overwrite: bool,
               progress: bool) -> tuple[Path, dict, str, str]:
    """The data root, the resolved configuration (config.json), the digest the run's checkpoints carry from
    now on and the one the checkpoint to resume carries (the saved config's: older by the fields a later
    tree added), once the configuration fits the world and the run folder (``_claim_run_folder``)."""
    if cfg.batch_size < world.size:
        raise ValueError(f"batch_size: {cfg.batch_size} is smaller than the {world.size} processes; "
                         f"the global batch must give every rank at least one window")
    if not world.is_main:
        world.barrier()  # rank 0 builds the default dataset (if missing) first
    root = Path(cfg.data) if cfg.data else default_dataset_root(progress=progress)
    if world.is_main:
        world.barrier()
    resolved = {**dataclasses.asdict(cfg), "data": str(root)}
    resumable = _resumable_config(resolved)
    config_digest = checkpoint_digest = config_hash(resumable)
    if resume and (run_dir / "config.json").exists():
        saved = _resumable_config(json.loads((run_dir / "config.json").read_text()))
        defaults = _resumable_config({**dataclasses.asdict(TrainConfig()), "data": str(root)})
        filled = _with_new_fields(saved, resumable, defaults)
        differing = sorted(k for k in set(filled) | set(resumable) if filled.get(k) != resumable.get(k))
        if differing:
            raise ValueError(f"--resume: {run_dir / 'config.json'} differs from this run's configuration "
                             f"in {differing}")
        checkpoint_digest = config_hash(saved)
    _claim_run_folder(run_dir, resume, overwrite, writer=world.is_main)
    return root, resolved, config_digest, checkpoint_digest


def _max_cameras(datasets: list[SceneDataset], cfg: TrainConfig) -> list[int]:
    """Per dataset the most cameras of a scene (the width of the view draws); ``views_per_step`` is checked
    against the fewest."""
    max_cameras = [max(len(scene.cameras) for scene in ds.scenes) for ds in datasets]
    fewest_cameras = min(min(len(sc.cameras) for sc in ds.scenes) for ds in datasets)
    if cfg.views_per_step is not None and cfg.views_per_step > fewest_cameras:
        raise ValueError(f"views_per_step: {cfg.views_per_step} is more than a training scene's cameras")
    return max_cameras


def _start_run(cfg: TrainConfig, world: World, run_dir: Path, config_digest: str, checkpoint_digest: str,
               datasets: list[SceneDataset], resume: bool, **stops) -> _Run:
    """Seed the RNGs, build the model (DDP-wrapped under torchrun), optimiser and schedule; with ``resume``,
    load the run folder's checkpoint (written under ``checkpoint_digest``) into them."""
    torch.manual_seed(cfg.seed)
    random.seed(cfg.seed)
    np.random.seed(cfg.seed)
    device = world.device
    model = DynamicsModel(cfg.model).to(device)
    loss_module = _SummedLoss(model, cfg)
    if world.distributed:
        from torch.nn.parallel import DistributedDataParallel

        loss_module = DistributedDataParallel(loss_module, device_ids=[device.index] if device.type == "cuda" else None)
    opt, sched = _optimizer(model, cfg, _steps_per_epoch(datasets, cfg))
    run = _Run(cfg=cfg, world=world, run_dir=run_dir, config_digest=config_digest, model=model,
               loss_module=loss_module, opt=opt, sched=sched,
               weights=[[np.ones(n) for n in ds.window_counts] for ds in datasets], **stops)
    if resume and run.ckpt_path.exists():
        ckpt = load_checkpoint(run.ckpt_path, checkpoint_digest)
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        run.weights = [[np.asarray(w) for w in per_ds] for per_ds in ckpt["weights"]]
        run.start_epoch, run.step, run.skipped = ckpt["epoch"], ckpt["step"], ckpt.get("skipped_steps", 0)
        run.start_batch = ckpt.get("batch", 0)
        _set_rng_state(ckpt["rng"])
    return run


def _open_run_folder(run_dir: Path, resolved: dict, step: int) -> None:
    """Rank 0, once everything is checked: the folder, its config.json, metrics.jsonl kept up to ``step``."""
    run_dir.mkdir(parents=True, exist_ok=True)
    with atomic_write(run_dir / "config.json") as tmp:
        tmp.write_text(json.dumps(resolved, indent=1))
    _metrics_up_to(run_dir / "metrics.jsonl", step)


def _train_epoch(run: _Run, datasets: list[SceneDataset], epoch: int, max_cameras: list[int]) -> bool:
    """The optimizer steps of epoch ``epoch`` (from the checkpoint's batch in the epoch a resumed run stopped
    in); True when the run stops before the epoch's end (``stop_after_steps`` or the time budget)."""
    cfg, world = run.cfg, run.world
    epoch_rng = np.random.default_rng([cfg.seed, epoch])
    batches = []
    for d, ds in enumerate(datasets):
        plan = _epoch_plan(ds, run.weights[d], cfg, epoch_rng)
        batches += [(d, plan[i:i + cfg.batch_size]) for i in range(0, len(plan), cfg.batch_size)]
    order = epoch_rng.permutation(len(batches))
    first = run.start_batch if epoch == run.start_epoch else 0
    for b in order[:first]:  # batches done before the checkpoint: replay their draws, read nothing
        _batch_draws(epoch_rng, batches[b], cfg, max_cameras)
    shards = [world.shard(list(range(len(batches[b][1])))) for b in order]
    loader = run.reader.read([(batches[b][0], [batches[b][1][i] for i in mine])
                              for b, mine in zip(order[first:], shards[first:])])
    bar = tqdm(zip(range(first, len(order)), order[first:], shards[first:], loader), total=len(order),
               initial=first, desc=f"epoch {epoch + 1}/{cfg.epochs}", disable=not run.progress)
    run.model.train()
    asked = time.perf_counter()
    for k, b, mine, samples in bar:
        # The time the loop waited for the loader's batch, logged beside the step's own time: where a
        # step's time goes (reading or training) is then in metrics.jsonl, on any machine.
        wait_s = time.perf_counter() - asked
        # Copied first and augmented on the device: on a GPU machine the loader workers keep the cores
        # busy, and the same tensor ops on the CPU took ~1.1 s a step there (H100, 12 workers).
        samples = _augmented([_sample_to(s, world.device) for s in samples], mine,
                             *_batch_draws(epoch_rng, batches[b], cfg, max_cameras), cfg)
        prep_s = time.perf_counter() - asked - wait_s
        global_loss = _optimizer_step(run, samples, len(batches[b][1]), epoch, wait_s, prep_s)
        asked = time.perf_counter()
        if global_loss is None:
            continue  # a non-finite step, skipped
        bar.set_postfix(loss=f"{global_loss:.4f}", wait=f"{wait_s:.2f}s")
        if run.stop_after_steps is not None and run.step >= run.stop_after_steps:
            run.close_board()
            return True
        # Every rank stops after the same step: the first at which any rank is past the deadline.
        if run.deadline is not None and k + 1 < len(order) and \
                float(world.all_reduce_sum(torch.tensor(float(time.monotonic() > run.deadline)))) > 0:
            _stop_mid_epoch(run, epoch, k + 1, len(order), bar)
            return True
    return False


def _augmented(samples: list[Sample], mine: list[int], groups, angles, keys, cfg: TrainConfig) -> list[Sample]:
    """This rank's samples (``mine``: their places in the global batch) under the batch's draws: cut to one
    contact group where ``groups[:, 0]`` is below ``cfg.isolation`` (the group ``groups[:, 1]`` picks), rotated
    about gravity by ``angles``, seen by the ``views_per_step`` cameras of lowest ``keys`` (None: off)."""
    if groups is not None:
        samples = [isolate_contact_group(s, float(groups[i, 1])) if groups[i, 0] < cfg.isolation else s
                   for s, i in zip(samples, mine)]
    if angles is not None:
        samples = [rotate_sample(s, float(angles[i])) for s, i in zip(samples, mine)]
    if keys is not None:
        samples = [some_views(s, sorted(np.argsort(keys[i][:len(s.cameras)])[:cfg.views_per_step].tolist()))
                   for s, i in zip(samples, mine)]
    return samples


def _optimizer_step(run: _Run, samples: list[Sample], windows: int, epoch: int, wait_s: float,
                    prep_s: float) -> float | None:
    """One optimizer step on this rank's ``samples`` of a global batch of ``windows``: the global loss, or
    None where the loss or a gradient is not finite (the step is skipped; ``max_bad_steps`` in a row stop
    the run). ``wait_s`` (the loader wait) and ``prep_s`` (the copy to the device and the augmentation) go
    into the step's log row with the step's own seconds, ``step_s``, from the samples on the device to the
    update launched (the loss's value has synchronised the device; the update's kernels finish inside the
    next step's time)."""
    cfg, world, opt = run.cfg, run.world, run.opt
    started = time.perf_counter()
    # Each rank's sum over its windows, scaled so DDP's average over ranks is the global mean.
    loss = run.loss_module(samples) * (world.size / windows)
    opt.zero_grad()
    loss.backward()
    global_loss = float(world.all_reduce_sum(loss.detach()) / world.size)
    run.step += 1
    if not (math.isfinite(global_loss) and _finite_gradients(run.model)):
        # Gradients are identical on every rank after the all-reduce, so all ranks skip together.
        opt.zero_grad()
        run.bad_in_a_row += 1
        run.skipped += 1
        run.write_log({"epoch": epoch, "step": run.step, "loss": None, "skipped": "non-finite loss or gradient"})
        if run.bad_in_a_row >= cfg.max_bad_steps:
            run.close_board()
            kept = f"the last good checkpoint {run.ckpt_path} is intact" if run.ckpt_path.exists() else \
                "no checkpoint had been written yet"
            raise RuntimeError(f"training stopped at step {run.step}: {run.bad_in_a_row} steps in a row had a "
                               f"non-finite loss or gradient (max_bad_steps={cfg.max_bad_steps}); {kept}")
        run.sched.step()
        return None
    run.bad_in_a_row = 0
    lr = opt.param_groups[0]["lr"]
    opt.step()
    run.sched.step()
    if run.board is not None:
        run.board.add_scalar("train/loss", global_loss, run.step)
        run.board.add_scalar("train/lr", lr, run.step)
    run.write_log({"epoch": epoch, "step": run.step, "loss": global_loss, "lr": lr, "time": time.time(),
                   "wait_s": round(wait_s, 4), "prep_s": round(prep_s, 4),
                   "step_s": round(time.perf_counter() - started, 4)})
    return global_loss


def _stop_mid_epoch(run: _Run, epoch: int, batch: int, batches: int, bar) -> None:
    """The time budget is spent after batch ``batch`` of ``batches``: a checkpoint there, the stop logged."""
    if run.world.is_main:
        run.write_checkpoint(epoch, batch)
        run.write_log({"epoch": epoch, "step": run.step, "event": "stopped", "batch": batch,
                       "reason": f"stop_after_minutes={run.stop_after_minutes}"})
    if run.progress:
        bar.close()
        print(f"stopped after {run.stop_after_minutes:g} minutes at step {run.step} (epoch {epoch + 1}, "
              f"batch {batch}/{batches}); resume continues from {run.ckpt_path}")
    run.close_board()
    run.world.barrier()


def _end_epoch(run: _Run, datasets: list[SceneDataset], val_sets: list, epoch: int) -> None:
    """After an epoch: the windows' hard-example weights for the next, the ranks' parameters compared, and on
    rank 0 the validation scores, the learning curve and the checkpoint."""
    cfg, world = run.cfg, run.world
    start = time.perf_counter()
    if cfg.hard_example_mining:
        run.weights = _score_windows(run.model, datasets, run.reader, cfg, world)
    digests = world.gather(digest(run.model.state_dict()))
    if len(set(digests)) != 1:
        raise RuntimeError(f"ranks hold different parameters after epoch {epoch + 1}: {digests}")
    run.write_log({"epoch": epoch, "step": run.step, "event": "epoch_end", "rank_parameter_digests": digests,
                   "skipped_steps": run.skipped, "scoring_s": round(time.perf_counter() - start, 3)})
    if world.is_main:
        if any(v is not None for v in val_sets):
            start = time.perf_counter()
            scores = _validate(run.model, val_sets, cfg, world.device)
            run.write_log({"epoch": epoch, "step": run.step, "event": "validation", "scenarios": scores,
                           "validation_s": round(time.perf_counter() - start, 3)})
            if run.progress:
                print("validation: " + "; ".join(
                    f"{s} CD {m['CD']:.2f} cm, δ_avg {m['delta_avg']:.1f} %"
                    + (f" (diverged on {', '.join(m['diverged'])})" if m["diverged"] else "")
                    for s, m in scores.items()))
            for s, m in scores.items():
                run.board.add_scalar(f"validation/{s}/CD", m["CD"], epoch + 1)
                run.board.add_scalar(f"validation/{s}/delta_avg", m["delta_avg"], epoch + 1)
            plot_learning_curve(run.run_dir)
        run.write_checkpoint(epoch + 1, 0)


class _Windows(torch.utils.data.Dataset):
    """Item ``(d, windows)``: the samples of windows ``windows`` of dataset ``d``, in that order."""

    def __init__(self, datasets: list[SceneDataset]):
        self.datasets = datasets

    def __getitem__(self, key: tuple[int, tuple[int, ...]]) -> list[Sample]:
        d, windows = key
        return [self.datasets[d][w] for w in windows]


class _Keys(torch.utils.data.Sampler):
    """The keys of the reader's current pass (the loader asks for them afresh at each pass)."""

    def __init__(self):
        self.keys: list = []

    def __iter__(self):
        return iter(self.keys)

    def __len__(self) -> int:
        return len(self.keys)


def _as_is(samples: list[Sample]) -> list[Sample]:
    return samples


def _loader_worker(_worker: int, spawned: bool) -> None:
    """A loader worker computes on one thread: torch's and OpenCV's pools default to every core, so 12
    workers would each start 16 threads beside the training process. Only a spawned worker resizes
    OpenCV's pool: in a forked one the parent's pool threads are gone and may have held its lock
    (seen: the forked workers of a CPU run hung). A spawned worker also hides the GPUs before Warp
    starts in it, since it reads on the CPU: on an H200 workers aborted at their exit ("terminate
    called without an active exception") while 60-135 s passed between epochs, and a CUDA context in
    each worker is the suspect (not confirmed on a GPU yet)."""
    torch.set_num_threads(1)
    if spawned:
        import cv2

        os.environ["CUDA_VISIBLE_DEVICES"] = ""
        cv2.setNumThreads(1)


class _WindowReader:
    """Reads batches of windows in ``workers`` processes ahead of the loop (0: in the loop), the same
    processes for the whole run: ``read(keys)`` hands them the next pass (an epoch, or hard-example
    scoring), so no pass waits for workers to start or stop. Reading has no randomness, so the samples,
    and the run, are the same for any number of workers. ``close()`` stops the workers.

    Training on CUDA, the workers are spawned, not forked: a forked child inherits Warp's CUDA context,
    and its CPU kernels (the id denoising) then fail to make it current ("Warp CUDA error 3"), seen on
    an H100 with 4 workers."""

    def __init__(self, datasets: list[SceneDataset], workers: int, device: torch.device):
        context = "spawn" if workers and torch.device(device).type == "cuda" else None
        self._keys = _Keys()
        # Its own generator: a pass's iterator draws the workers' base seed, and from the global RNG
        # that draw would shift the training's random numbers (random_point pooling) by worker count.
        self.loader = torch.utils.data.DataLoader(
            _Windows(datasets), batch_size=None, sampler=self._keys, num_workers=workers, collate_fn=_as_is,
            worker_init_fn=functools.partial(_loader_worker, spawned=context == "spawn"),
            prefetch_factor=4 if workers else None, persistent_workers=workers > 0, multiprocessing_context=context,
            generator=torch.Generator().manual_seed(0))

    def read(self, keys: list[tuple[int, tuple[int, ...]]]):
        """An iterator over the samples of ``keys`` (see ``_Windows``), one list a key."""
        self._keys.keys = [(int(d), tuple(int(w) for w in windows)) for d, windows in keys]
        return iter(self.loader)

    def close(self) -> None:
        # torch has no public way to stop persistent workers: its iterator's own shutdown.
        iterator = getattr(self.loader, "_iterator", None)  # None: no worker started
        self.loader._iterator = None
        if iterator is not None:
            try:
                iterator._shutdown_workers()
            except RuntimeError as e:  # a worker that died on its way out ("killed by signal"): nothing was lost
                warnings.warn(f"a loader worker ended badly while stopping: {e}", RuntimeWarning, stacklevel=2)


def _score_windows(model: DynamicsModel, datasets, reader: _WindowReader, cfg: TrainConfig, world: World) -> list:
    """Hard-example mining: every window's loss, as sampling weights per scene (windows shared out over ranks,
    scored ``batch_size`` at a time)."""
    model.eval()
    weights = []
    with torch.no_grad():
        for d, ds in enumerate(datasets):
            sizes = ds.window_counts
            flat = torch.zeros(len(ds.windows), dtype=torch.float64)
            mine = world.shard(list(range(len(ds.windows))))
            groups = [mine[i:i + cfg.batch_size] for i in range(0, len(mine), cfg.batch_size)]
            for group, samples in zip(groups, reader.read([(d, group) for group in groups])):
                losses = batch_loss(model, [_sample_to(s, world.device) for s in samples], cfg)
                flat[group] = losses.double().cpu()
            flat = world.all_reduce_sum(flat).numpy()
            weights.append([np.maximum(part, 1e-8) for part in np.split(flat, np.cumsum(sizes)[:-1])])
    model.train()
    return weights
