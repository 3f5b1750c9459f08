"""Training configuration: TrainConfig (optimiser, loss and model nested), the presets, and the
command line's resolution of a preset, a JSON file and ``--set`` overrides into one TrainConfig."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from ..model import ModelConfig
from ..utils.typed_config import build, merge, parse_override

__all__ = ["OptimizerConfig", "LossConfig", "TrainConfig", "PRESETS", "PER_SCENARIO_PRESETS", "config_from_args"]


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
    cross_data: a second test root the final model is also evaluated on (into ``run/cross/``): "auto"
        (the embedded cross-simulator split when ``data`` is the embedded default, else none), a
        dataset root, or None (none).
    """

    data: str | None = None
    cross_data: str | None = "auto"
    scenarios: tuple[str, ...] = ("bowling", "cube_stacks")
    future: int = 3  # K
    batch_size: int = 12
    epochs: int = 50
    samples_per_scene: int = 10
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    hard_example_mining: bool = True
    rotation_augmentation: bool = True
    isolation: float = 0.0  # share of windows cut to one contact group of their objects (loss.isolate_contact_group)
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
        if not 0.0 <= self.isolation <= 1.0:
            raise ValueError(f"isolation: expected a share of windows in [0, 1], got {self.isolation}")
        if self.isolation > 0 and self.loss.lambda_rend > 0:
            raise ValueError(f"isolation: {self.isolation} needs loss.lambda_rend = 0 (an isolated window's images "
                             f"still show the objects it removes), got lambda_rend = {self.loss.lambda_rend}")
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


# quick: CPU-sized (README's first command), both scenarios in one run (reported per scenario), on the
# position loss alone: on 2 cores the rendering term costs a quarter more per step and, measured over the
# same 192 steps, gave a weaker model on cube stacks (docs/architecture.md, "The default CPU run").
# Its network corrects the rigid prior (each object's last rigid motion again, + gravity, lifted onto the
# table): of the priors it learned the most in the budget and carried over best to the cross-simulator
# split (docs/results.md, "Generalisation"); with Coulomb friction at the table (mu = 0.25, a round body
# spun up as a solid ball), which took the fixture scene and both splits past every reference
# (docs/results.md, "Friction in the prior"). 7 epochs of 3 windows a scene: 252 steps over the default
# data's 46 training scenes.
_QUICK = dict(batch_size=4, epochs=7, samples_per_scene=3, hard_example_mining=False, validation_scenes=1,
              loss=dict(lambda_rend=0.0), optimizer=dict(warmup_epochs=0.5, milestones=(0.6, 0.85)),
              model=dict(prior="rigid", prior_friction=0.25))
# Presets are TrainConfig overrides (nested mappings); TrainConfig's own defaults are the released code's.
PRESETS = {
    "quick": _QUICK,
    # medium: the quick preset for 3.5 times the steps (10 epochs of 8 windows a scene, 2 scenes a scenario
    # held back: 880 steps), under 30 minutes a seed on 2 cores with the data and both evaluations, for
    # results over seeds a user can trust without a GPU (docs/results.md). Its prior's mu is the data's:
    # default-v7's lone sliding balls slow as mu = 0.48 would; with it every cell of both splits beats
    # every reference at p < 0.05 over 3 seeds, with 0.25 and 0.4 own-split bowling CD did not.
    "medium": {**_QUICK, "epochs": 10, "samples_per_scene": 8, "validation_scenes": 2,
               "model": dict(prior="rigid", prior_friction=0.48)},
    # paper: one scenario per run (--scenario), the released objective, schedule and augmentation.
    "paper": dict(batch_size=12, epochs=50, samples_per_scene=10, hard_example_mining=True, validation_scenes=2,
                  loader_workers=8,
                  model=ModelConfig.paper().to_dict()),
}
PER_SCENARIO_PRESETS = ("paper",)  # presets that train one scenario per run, as the paper's tables are per scenario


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
