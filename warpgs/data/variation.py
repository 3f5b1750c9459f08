"""What varies from one simulated scene to the next: the typed options of a data spec.

A spec's ``"variation"`` mapping builds a :class:`SceneVariation`: the ranges scenes are drawn from
(:class:`SceneRanges`), the physics engine, a per-scene camera rig, Gaussians per object, the level of
the pose-estimate noise and whether Gaussians exist only where some camera sees the surface. A model
trained on one fixed simulator, rig and density learns that simulator; these options vary what a
model must not rely on (docs/architecture.md, "Simulated data and generalisation").

``SceneVariation()`` is the fixed scheme the paper-sized benchmarks were built with (their scenes
stay byte for byte as they were); :data:`VARIED` is the default data's training distribution and
:data:`CROSS` the cross-simulator test split's (another engine and contact model, other contact
parameters, another rig and density, pins and layouts as an independent generator draws them).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

import numpy as np

from ..utils.typed_config import build

__all__ = ["SceneRanges", "SceneVariation", "VARIED", "CROSS", "SIMULATORS", "PIN_LAYOUTS", "variation_from_spec",
           "scene_rig"]

SIMULATORS = ("xpbd", "mujoco")  # newton's SolverXPBD; newton's SolverMuJoCo (MuJoCo's own C engine on CPU)
PIN_LAYOUTS = ("rows", "scattered")  # bowling rows; pins at random spots of a disc ahead of the ball


def _check_range(name: str, value: tuple, low: float = 0.0) -> None:
    lo, hi = value
    if not (np.isfinite(lo) and np.isfinite(hi) and low <= lo <= hi):
        raise ValueError(f"{name}: expected a range (low, high) with {low} <= low <= high, got {value}")


@dataclass(frozen=True, kw_only=True)
class SceneRanges:
    """The uniform ranges (low, high) objects and initial conditions are drawn from.

    Lengths in m, masses in kg, speeds in m/s. Counts are inclusive. The defaults are the fixed
    scheme every earlier benchmark was built with.
    """

    pins: tuple[int, int] = (3, 10)
    pin_radius: tuple[float, float] = (0.011, 0.015)
    pin_half_height: tuple[float, float] = (0.028, 0.04)  # of the capsule's cylinder
    pin_size_jitter: float = 0.0  # each pin's radius and height times U(1 - j, 1 + j) around the scene's
    pin_spacing: tuple[float, float] = (2.6, 3.4)  # rows layout: pin centres apart, in pin diameters
    pin_layouts: tuple[str, ...] = ("rows",)  # drawn per scene from these (PIN_LAYOUTS)
    pin_mass: tuple[float, float] = (0.02, 0.05)
    pin_friction: tuple[float, float] = (0.3, 0.7)
    ball_radius: tuple[float, float] = (0.03, 0.042)
    ball_mass: tuple[float, float] = (0.15, 0.4)
    ball_friction: tuple[float, float] = (0.3, 0.6)
    ball_distance: tuple[float, float] = (0.12, 0.2)  # behind the first row (a scattered disc lies ahead of it)
    ball_speed: tuple[float, float] = (1.0, 2.0)
    ball_rolling: float = 0.0  # probability that the ball starts rolling (spin v / r) rather than sliding
    cubes: tuple[int, int] = (2, 10)
    cube_edge: tuple[float, float] = (0.05, 0.12)
    cube_offset: float = 0.08  # std of a cube's horizontal offset on the one below, in edges
    cube_density: tuple[float, float] = (300.0, 800.0)  # kg / m^3
    cube_friction: tuple[float, float] = (0.3, 0.8)
    push_speed: tuple[float, float] = (1.5, 3.0)
    table_friction: tuple[float, float] = (0.4, 0.8)
    angular_damping: tuple[float, float] = (0.0, 0.0)  # per scene (XPBD)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "pin_layouts":
                if not value or any(v not in PIN_LAYOUTS for v in value):
                    raise ValueError(f"scene_ranges.pin_layouts: expected some of {PIN_LAYOUTS}, got {value}")
            elif isinstance(value, tuple):
                _check_range(f"scene_ranges.{f.name}", value, low=1 if f.name in ("pins", "cubes") else 0.0)
            else:
                bound = 10.0 if f.name == "cube_offset" else 1.0
                if not 0.0 <= value <= bound:
                    raise ValueError(f"scene_ranges.{f.name}: expected a number in [0, {bound:g}], got {value}")
        if self.pins[1] > 21 or self.cubes[1] > 16:
            raise ValueError(f"scene_ranges: at most 21 pins and 16 cubes (the seg palette), got {self.pins}, "
                             f"{self.cubes}")


@dataclass(frozen=True, kw_only=True)
class SceneVariation:
    """Per-scene options of a data spec besides the objects' ranges.

    simulator: "xpbd" (newton's SolverXPBD, 20 substeps a frame) or "mujoco" (newton's SolverMuJoCo on
        MuJoCo's C engine: soft constraint contacts, 30 substeps a frame).
    rig_jitter: each scene's cameras are the rig's ring with its radius and height times
        U(1 - j, 1 + 2 j), its field of view times U(1 - j / 2, 1 + j / 2), its start angle turned
        by U(0, 360 j) degrees and its target moved by up to 5 j cm (0: the rig as it is).
    gaussians_per_object: (low, high) drawn per scene; (n, n) for a fixed count.
    pose_noise: the per-camera pose-estimate errors' sigma (drawn in 1-5 mm and 0.5-2 degrees) times
        a factor drawn per scene in this range.
    visible_only: the share of scenes (drawn per scene) whose Gaussians lie only on surface a camera sees
        (within 2 mm and a pixel of its depth image), as a Gaussian-splatting fit has none on faces pressed
        to the table or to another object; the other scenes cover the whole surface, as a fit that fills
        in the hidden faces (or another generator) does. A model trained on one of the two learns where
        an object's lowest Gaussian sits and fails on the other.
    """

    scene_ranges: SceneRanges = field(default_factory=SceneRanges)
    simulator: str = "xpbd"
    rig_jitter: float = 0.0
    gaussians_per_object: tuple[int, int] | None = None  # None: the spec's fixed count
    pose_noise: tuple[float, float] = (1.0, 1.0)
    visible_only: float = 0.0

    def __post_init__(self) -> None:
        if self.simulator not in SIMULATORS:
            raise ValueError(f"variation.simulator: expected one of {SIMULATORS}, got {self.simulator!r}")
        if not 0.0 <= self.rig_jitter <= 1.0:
            raise ValueError(f"variation.rig_jitter: expected a number in [0, 1], got {self.rig_jitter}")
        if self.gaussians_per_object is not None:
            _check_range("variation.gaussians_per_object", self.gaussians_per_object, low=1)
        _check_range("variation.pose_noise", self.pose_noise)
        if not 0.0 <= self.visible_only <= 1.0:
            raise ValueError(f"variation.visible_only: expected a share of scenes in [0, 1], got {self.visible_only}")

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def scene_visible_only(self, seed: int) -> bool:
        """Whether scene ``seed`` keeps Gaussians only where a camera sees the surface (``visible_only``'s share)."""
        return bool(np.random.default_rng([seed, 29]).random() < self.visible_only)


# The default data's training distribution: wide ranges around the fixed scheme's, both pin layouts,
# rolling and sliding balls, damped spin, a jittered rig, 60-160 Gaussians an object,
# noise from half to twice the fixed level, and half the scenes with Gaussians only where a camera sees
# the surface.
VARIED = SceneVariation(
    scene_ranges=SceneRanges(pins=(2, 10), pin_radius=(0.01, 0.028), pin_half_height=(0.025, 0.05),
                             pin_size_jitter=0.05, pin_spacing=(2.2, 4.0), pin_layouts=("rows", "scattered"),
                             pin_mass=(0.015, 0.08), pin_friction=(0.2, 0.8), ball_radius=(0.025, 0.045),
                             ball_mass=(0.1, 0.5), ball_friction=(0.2, 0.7), ball_distance=(0.1, 0.45),
                             ball_speed=(0.8, 2.5), ball_rolling=0.5, cubes=(2, 10), cube_edge=(0.04, 0.12),
                             cube_offset=0.12, cube_density=(200.0, 1000.0), cube_friction=(0.2, 0.9),
                             push_speed=(1.0, 3.5), table_friction=(0.3, 0.9),
                             angular_damping=(0.0, 0.3)),
    rig_jitter=0.3, gaussians_per_object=(60, 160), pose_noise=(0.5, 2.0), visible_only=0.5)

# The cross-simulator test split: MuJoCo's engine and contact model, its own contact parameters,
# pins drawn as the vendored fixture's independent generator draws them (larger, scattered, a rolling
# ball from further away), the cross3 rig and another Gaussian density.
CROSS = SceneVariation(
    scene_ranges=SceneRanges(pins=(3, 8), pin_radius=(0.018, 0.027), pin_half_height=(0.03, 0.045),
                             pin_size_jitter=0.04, pin_layouts=("scattered", "rows"), pin_mass=(0.03, 0.07),
                             pin_friction=(0.25, 0.5), ball_radius=(0.03, 0.04), ball_mass=(0.2, 0.35),
                             ball_friction=(0.3, 0.5), ball_distance=(0.2, 0.42), ball_speed=(1.0, 1.8),
                             ball_rolling=1.0, cubes=(3, 8), cube_edge=(0.05, 0.1), cube_offset=0.1,
                             cube_density=(400.0, 900.0), cube_friction=(0.3, 0.6), push_speed=(1.5, 3.0),
                             table_friction=(0.4, 0.7)),
    simulator="mujoco", rig_jitter=0.1, gaussians_per_object=(150, 150), pose_noise=(0.7, 1.5), visible_only=1.0)


def variation_from_spec(spec: dict) -> SceneVariation:
    """The :class:`SceneVariation` of a data spec (its ``"variation"`` mapping; absent: the fixed scheme)."""
    value = spec.get("variation")
    if value is None:
        return SceneVariation()
    if isinstance(value, SceneVariation):
        return value
    return build(SceneVariation, value, "variation.")


def scene_rig(rig: str, width: int, height: int, jitter: float, seed: int):
    """The cameras of one scene: the shipped ``rig`` (assets/rigs), jittered as ``SceneVariation.rig_jitter`` says."""
    from ..core.cameras import Cameras

    params = {**Cameras.rig_parameters(rig), "width": width, "height": height}
    if jitter:
        rng = np.random.default_rng([seed, 17])
        params["radius"] *= rng.uniform(1 - jitter, 1 + 2 * jitter)
        params["elevation"] *= rng.uniform(1 - jitter, 1 + 2 * jitter)
        params["fov_x_deg"] = float(np.clip(params["fov_x_deg"] * rng.uniform(1 - jitter / 2, 1 + jitter / 2), 30, 120))
        params["start_angle_deg"] += rng.uniform(0, 360 * jitter)
        target = np.asarray(params["target"], dtype=float)
        target[:2] += rng.uniform(-0.05, 0.05, 2) * jitter
        params["target"] = tuple(float(v) for v in target)
    return Cameras.ring(**params)
