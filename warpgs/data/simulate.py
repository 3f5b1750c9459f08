"""Scene sampling and rigid-body simulation (newton, SolverXPBD) of the paper's two scenarios.

- bowling: one ball rolled at 3-10 toy pins set in rows (pins are capsules);
- cube_stacks: a tower of 2-10 toy cubes (5-12 cm) collapsed by a push.

Sizes, counts, layouts, masses, friction, colours, push direction and speed are
randomised from one seed; frame 0 is the push, so only the interaction is kept.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import warp as wp

from ..utils.conventions import FPS

__all__ = ["SimObject", "SimScene", "sample_scene", "build_model", "simulate", "body_poses", "SUBSTEPS"]

SUBSTEPS = 20  # XPBD substeps per frame; even, so a frame's substeps end in the state buffer they start from


@dataclass
class SimObject:
    kind: str  # "ball", "pin" or "cube"
    size: tuple  # ball (radius,), pin (radius, half_height of the cylinder part), cube (edge,)
    mass: float  # [kg]
    friction: float
    colour: tuple  # render albedo in [0, 1]
    position: tuple  # initial centre [m]
    velocity: tuple = (0.0, 0.0, 0.0)  # initial linear velocity [m/s]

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
    notes: dict = field(default_factory=dict)


def _pastel(rng) -> tuple:
    return tuple(float(c) for c in 0.25 + 0.7 * rng.random(3))


def sample_scene(scenario: str, seed: int) -> SimScene:
    """Random objects and initial conditions of one scene."""
    rng = np.random.default_rng(seed)
    objects: list[SimObject] = []
    if scenario == "bowling":
        count = int(rng.integers(3, 11))
        r, hh = rng.uniform(0.011, 0.015), rng.uniform(0.028, 0.04)
        spacing = rng.uniform(2.6, 3.4) * 2 * r
        heading = rng.uniform(0, 2 * np.pi)
        fwd, side = np.array([np.cos(heading), np.sin(heading)]), np.array([-np.sin(heading), np.cos(heading)])
        placed, row = 0, 0
        while placed < count:
            for j in range(row + 1):
                if placed == count:
                    break
                xy = fwd * row * spacing * 0.87 + side * (j - row / 2) * spacing + rng.normal(0, 0.002, 2)
                objects.append(SimObject("pin", (r, hh), float(rng.uniform(0.02, 0.05)), float(rng.uniform(0.3, 0.7)),
                                         _pastel(rng), (xy[0], xy[1], hh + r)))
                placed += 1
            row += 1
        ball_r = rng.uniform(0.03, 0.042)
        start = -fwd * rng.uniform(0.12, 0.2) + side * rng.normal(0, 0.01)
        aim = np.arctan2(*(-start[::-1])) + rng.normal(0, 0.05)
        speed = rng.uniform(1.0, 2.0)
        objects.insert(0, SimObject("ball", (ball_r,), float(rng.uniform(0.15, 0.4)), float(rng.uniform(0.3, 0.6)),
                                    _pastel(rng), (start[0], start[1], ball_r),
                                    (speed * np.cos(aim), speed * np.sin(aim), 0.0)))
    elif scenario == "cube_stacks":
        count = int(rng.integers(2, 11))
        z = 0.0
        for _ in range(count):
            edge = float(rng.uniform(0.05, 0.12))
            xy = rng.normal(0, 0.08 * edge, 2)
            density = rng.uniform(300, 800)
            objects.append(SimObject("cube", (edge,), float(density * edge ** 3), float(rng.uniform(0.3, 0.8)),
                                     _pastel(rng), (xy[0], xy[1], z + edge / 2)))
            z += edge
        # Knock a lower cube (above the bottom one, which the tower pins down) out: the ones above fall.
        pushed = int(rng.integers(min(1, count - 1), max(2, (count + 1) // 2)))
        angle = rng.uniform(0, 2 * np.pi)
        speed = rng.uniform(1.5, 3.0)
        o = objects[pushed]
        o.velocity = (speed * np.cos(angle), speed * np.sin(angle), 0.0)
    else:
        raise ValueError(f"scenario: expected 'bowling' or 'cube_stacks', got {scenario!r}")
    return SimScene(scenario, seed, objects, float(rng.uniform(0.4, 0.8)))


def build_model(scene: SimScene, device: str = "cpu"):
    """newton model with the table (ground plane, shape 0) and one body + shape per object (shape i + 1)."""
    import newton

    builder = newton.ModelBuilder()
    builder.add_ground_plane(cfg=newton.ModelBuilder.ShapeConfig(mu=scene.table_friction), color=(0.5, 0.5, 0.5))
    for o in scene.objects:
        cfg = newton.ModelBuilder.ShapeConfig(density=o.mass / o.volume, mu=o.friction, restitution=0.2)
        body = builder.add_body(xform=wp.transform(wp.vec3(*o.position), wp.quat_identity()))
        if o.kind == "ball":
            builder.add_shape_sphere(body, radius=o.size[0], cfg=cfg, color=o.colour)
        elif o.kind == "pin":
            builder.add_shape_capsule(body, radius=o.size[0], half_height=o.size[1], cfg=cfg, color=o.colour)
        else:
            h = o.size[0] / 2
            builder.add_shape_box(body, hx=h, hy=h, hz=h, cfg=cfg, color=o.colour)
    return builder.finalize(device=device)


def simulate(scene: SimScene, num_frames: int, device: str = "cpu"):
    """Run the scene, yielding ``(frame, model, state)`` once per video frame (frame 0 = the push).

    Body i of ``state.body_q`` is ``scene.objects[i]``; read it before the next iteration. A frame's
    substeps are captured once as a Warp graph and replayed (on CPU as on CUDA): the same kernels with
    the same arguments, without the per-launch Python cost. On CUDA the contacts are sorted and the
    solver's atomics ordered (``GPU_TO_GPU``: Warp's mode meant to match across GPUs); CPU is deterministic
    as it is (one thread) and keeps its default kernels, so CPU results stay as they were.
    """
    import newton

    model = build_model(scene, device)
    cuda = model.device.is_cuda
    solver = newton.solvers.SolverXPBD(model, iterations=6,
                                       deterministic=wp.DeterministicMode.GPU_TO_GPU if cuda else None)
    s0, s1 = model.state(), model.state()
    control = model.control()
    pipeline = newton.CollisionPipeline(model, deterministic=cuda)
    contacts = pipeline.contacts()
    qd = s0.body_qd.numpy()
    qd[:, :3] = np.array([o.velocity for o in scene.objects])  # newton: linear velocity first
    s0.body_qd.assign(qd)
    dt = 1.0 / FPS / SUBSTEPS

    def substeps():
        nonlocal s0, s1
        for _ in range(SUBSTEPS):
            s0.clear_forces()
            pipeline.collide(s0, contacts)
            solver.step(s0, s1, control, contacts, dt)
            s0, s1 = s1, s0

    frame_graph = None
    for frame in range(num_frames):
        if frame:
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
