"""Scene sampling and rigid-body simulation (newton: SolverXPBD or SolverMuJoCo) of the paper's two scenarios.

- bowling: one ball rolled at 3-10 toy pins set in rows or scattered (pins are capsules);
- cube_stacks: a tower of 2-10 toy cubes (5-12 cm) collapsed by a push.

Sizes, counts, layouts, masses, friction, contact parameters, colours, push direction and speed are
drawn from one seed within a :class:`~warpgs.data.variation.SceneRanges`; frame 0 is the push, so
only the interaction is kept.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import warp as wp

from ..utils.conventions import FPS
from .variation import SIMULATORS, SceneRanges

__all__ = ["SimObject", "SimScene", "sample_scene", "build_model", "simulate", "body_poses", "SUBSTEPS"]

# Substeps per frame of each simulator; even, so a frame's substeps end in the state buffer they start from.
SUBSTEPS = {"xpbd": 20, "mujoco": 30}


@dataclass
class SimObject:
    kind: str  # "ball", "pin" or "cube"
    size: tuple  # ball (radius,), pin (radius, half_height of the cylinder part), cube (edge,)
    mass: float  # [kg]
    friction: float
    colour: tuple  # render albedo in [0, 1]
    position: tuple  # initial centre [m]
    velocity: tuple = (0.0, 0.0, 0.0)  # initial linear velocity [m/s]
    spin: tuple = (0.0, 0.0, 0.0)  # initial angular velocity [rad/s], world frame

    @property
    def volume(self) -> float:
        if self.kind == "ball":
            return 4 / 3 * np.pi * self.size[0] ** 3
        if self.kind == "pin":
            r, hh = self.size
            return np.pi * r * r * 2 * hh + 4 / 3 * np.pi * r ** 3
        return self.size[0] ** 3

    @property
    def extents(self) -> tuple:
        """Full extents along the local axes [m] (pins stand along local z)."""
        if self.kind == "ball":
            return (2 * self.size[0],) * 3
        if self.kind == "pin":
            r, hh = self.size
            return (2 * r, 2 * r, 2 * (hh + r))
        return (self.size[0],) * 3


@dataclass
class SimScene:
    scenario: str
    seed: int
    objects: list[SimObject]
    table_friction: float
    angular_damping: float = 0.0  # XPBD's angular damping
    notes: dict = field(default_factory=dict)


def _pastel(rng) -> tuple:
    return tuple(float(c) for c in 0.25 + 0.7 * rng.random(3))


def sample_scene(scenario: str, seed: int, ranges: SceneRanges | None = None) -> SimScene:
    """Random objects and initial conditions of one scene, drawn from ``ranges`` (default: the fixed
    scheme). Draws beyond the fixed scheme's (layouts, spin, damping, per-pin sizes) come
    from a second generator, so scenes of the fixed scheme stay as they were."""
    ranges = SceneRanges() if ranges is None else ranges
    rng = np.random.default_rng(seed)
    extra = np.random.default_rng([seed, 1])
    objects: list[SimObject] = []
    if scenario == "bowling":
        count = int(rng.integers(ranges.pins[0], ranges.pins[1] + 1))
        r, hh = rng.uniform(*ranges.pin_radius), rng.uniform(*ranges.pin_half_height)
        spacing = rng.uniform(*ranges.pin_spacing) * 2 * r
        heading = rng.uniform(0, 2 * np.pi)
        fwd, side = np.array([np.cos(heading), np.sin(heading)]), np.array([-np.sin(heading), np.cos(heading)])
        layout = ranges.pin_layouts[int(extra.integers(len(ranges.pin_layouts)))]
        spots = _pin_spots(count, r, spacing, fwd, side, layout, extra)
        jitter = ranges.pin_size_jitter
        for xy in spots:
            if layout == "rows":  # placement noise, drawn pin by pin as the fixed scheme drew it
                xy = xy + rng.normal(0, 0.002, 2)
            rj, hj = (float(v) for v in extra.uniform(1 - jitter, 1 + jitter, 2)) if jitter else (1.0, 1.0)
            mass, friction, colour = (float(rng.uniform(*ranges.pin_mass)), float(rng.uniform(*ranges.pin_friction)),
                                      _pastel(rng))
            objects.append(SimObject("pin", (r * rj, hh * hj), mass, friction, colour,
                                     (float(xy[0]), float(xy[1]), hh * hj + r * rj)))
        ball_r = rng.uniform(*ranges.ball_radius)
        start = -fwd * rng.uniform(*ranges.ball_distance) + side * rng.normal(0, 0.01)
        aim = np.arctan2(*(-start[::-1])) + rng.normal(0, 0.05)
        speed = rng.uniform(*ranges.ball_speed)
        velocity = (speed * np.cos(aim), speed * np.sin(aim), 0.0)
        # Rolling without slipping: spin about the horizontal axis across the motion, |w| = v / r.
        rolling = extra.random() < ranges.ball_rolling
        spin = (float(-velocity[1] / ball_r), float(velocity[0] / ball_r), 0.0) if rolling else (0.0, 0.0, 0.0)
        objects.insert(0, SimObject("ball", (ball_r,), float(rng.uniform(*ranges.ball_mass)),
                                    float(rng.uniform(*ranges.ball_friction)), _pastel(rng),
                                    (start[0], start[1], ball_r), velocity, spin))
    elif scenario == "cube_stacks":
        count = int(rng.integers(ranges.cubes[0], ranges.cubes[1] + 1))
        z = 0.0
        for _ in range(count):
            edge = float(rng.uniform(*ranges.cube_edge))
            xy = rng.normal(0, ranges.cube_offset * edge, 2)
            density = rng.uniform(*ranges.cube_density)
            friction = float(rng.uniform(*ranges.cube_friction))
            objects.append(SimObject("cube", (edge,), float(density * edge ** 3), friction, _pastel(rng),
                                     (xy[0], xy[1], z + edge / 2)))
            z += edge
        # Knock a lower cube (above the bottom one, which the tower pins down) out: the ones above fall.
        pushed = int(rng.integers(min(1, count - 1), max(2, (count + 1) // 2)))
        angle = rng.uniform(0, 2 * np.pi)
        speed = rng.uniform(*ranges.push_speed)
        o = objects[pushed]
        o.velocity = (speed * np.cos(angle), speed * np.sin(angle), 0.0)
    else:
        raise ValueError(f"scenario: expected 'bowling' or 'cube_stacks', got {scenario!r}")
    table_friction = float(rng.uniform(*ranges.table_friction))
    return SimScene(scenario, seed, objects, table_friction,
                    angular_damping=float(extra.uniform(*ranges.angular_damping)))


def _pin_spots(count: int, r: float, spacing: float, fwd, side, layout: str, extra) -> list:
    """Pin centres (x, y): bowling rows along ``fwd``, or random spots of a disc ahead of the ball at
    least 2.4 radii apart (``scattered``)."""
    if layout == "rows":
        spots, row = [], 0
        while len(spots) < count:
            for j in range(row + 1):
                if len(spots) == count:
                    break
                spots.append(fwd * row * spacing * 0.87 + side * (j - row / 2) * spacing)
            row += 1
        return spots
    disc = max(3.0 * r * np.sqrt(count), 0.06)
    spots = []
    for _ in range(200 * count):
        if len(spots) == count:
            break
        a, d = extra.uniform(0, 2 * np.pi), disc * np.sqrt(extra.random())
        xy = fwd * disc * 0.6 + d * np.array([np.cos(a), np.sin(a)])
        if all(np.linalg.norm(xy - s) >= 2.4 * r for s in spots):
            spots.append(xy)
    for _ in range(count - len(spots)):  # a crowded disc: the rest in a row behind it
        spots.append(fwd * (disc * 1.7 + 2.6 * r * len(spots)))
    return spots


def build_model(scene: SimScene, device: str = "cpu"):
    """newton model with the table (ground plane, shape 0) and one body + shape per object (shape i + 1)."""
    import newton

    builder = newton.ModelBuilder()
    builder.add_ground_plane(cfg=newton.ModelBuilder.ShapeConfig(mu=scene.table_friction), color=(0.5, 0.5, 0.5))
    for o in scene.objects:
        cfg = newton.ModelBuilder.ShapeConfig(density=o.mass / o.volume, mu=o.friction)
        body = builder.add_body(xform=wp.transform(wp.vec3(*o.position), wp.quat_identity()))
        if o.kind == "ball":
            builder.add_shape_sphere(body, radius=o.size[0], cfg=cfg, color=o.colour)
        elif o.kind == "pin":
            builder.add_shape_capsule(body, radius=o.size[0], half_height=o.size[1], cfg=cfg, color=o.colour)
        else:
            h = o.size[0] / 2
            builder.add_shape_box(body, hx=h, hy=h, hz=h, cfg=cfg, color=o.colour)
    return builder.finalize(device=device)


def simulate(scene: SimScene, num_frames: int, device: str = "cpu", simulator: str = "xpbd"):
    """Run the scene, yielding ``(frame, model, state)`` once per video frame (frame 0 = the push).

    ``simulator``: "xpbd" (newton's SolverXPBD: position-based contacts, 6 iterations, 20 substeps a
    frame) or "mujoco" (newton's SolverMuJoCo: MuJoCo's soft constraint contacts, elliptic cones, 30
    substeps a frame; on CPU MuJoCo's own C engine, on CUDA mujoco_warp).

    Body i of ``state.body_q`` is ``scene.objects[i]``; read it before the next iteration. A frame's
    XPBD substeps are captured once as a Warp graph and replayed (on CPU as on CUDA): the same kernels with
    the same arguments, without the per-launch Python cost. On CUDA the contacts are sorted and the
    solver's atomics ordered (``GPU_TO_GPU``: Warp's mode meant to match across GPUs); CPU is deterministic
    as it is (one thread) and keeps its default kernels, so CPU results stay as they were.
    """
    import newton

    if simulator not in SIMULATORS:
        raise ValueError(f"simulator: expected one of {SIMULATORS}, got {simulator!r}")
    model = build_model(scene, device)
    cuda = model.device.is_cuda
    s0, s1 = model.state(), model.state()
    control = model.control()
    qd = s0.body_qd.numpy()
    qd[:, :3] = np.array([o.velocity for o in scene.objects])  # newton: linear velocity first
    qd[:, 3:] = np.array([o.spin for o in scene.objects])
    s0.body_qd.assign(qd)
    dt = 1.0 / FPS / SUBSTEPS[simulator]
    if simulator == "mujoco":
        # MuJoCo integrates the free joints' coordinates: their velocities are the bodies'.
        s0.joint_qd.assign(qd.reshape(-1))
        solver = newton.solvers.SolverMuJoCo(model, use_mujoco_cpu=not cuda, cone="elliptic", iterations=50)
        pipeline = contacts = None  # MuJoCo finds its own contacts
    else:
        solver = newton.solvers.SolverXPBD(model, iterations=6, angular_damping=scene.angular_damping,
                                           deterministic=wp.DeterministicMode.GPU_TO_GPU if cuda else None)
        pipeline = newton.CollisionPipeline(model, deterministic=cuda)
        contacts = pipeline.contacts()

    def substeps():
        nonlocal s0, s1
        for _ in range(SUBSTEPS[simulator]):
            s0.clear_forces()
            if pipeline is not None:
                pipeline.collide(s0, contacts)
            solver.step(s0, s1, control, contacts, dt)
            s0, s1 = s1, s0

    # XPBD's substeps are Warp kernels alone, so a graph can replay them; MuJoCo's C engine runs on the host.
    capturable = simulator == "xpbd"
    frame_graph = None
    for frame in range(num_frames):
        if frame:
            if not capturable:
                substeps()
            else:
                if frame_graph is None:
                    with wp.ScopedCapture(device=model.device) as capture:  # records, runs nothing
                        substeps()
                    frame_graph = capture.graph
                wp.capture_launch(frame_graph)
        yield frame, model, s0


def body_poses(body_q: np.ndarray) -> np.ndarray:
    """newton body transforms (M, 7: p, quat x y z w) -> (M, 4, 4) world-from-object."""
    p, q = body_q[:, :3], body_q[:, 3:]
    x, y, z, w = q.T
    R = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                  2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                  2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], 1).reshape(-1, 3, 3)
    T = np.tile(np.eye(4), (len(p), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, p
    return T
