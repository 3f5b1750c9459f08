"""Find the push that explains the images: optimise a ball's initial velocity through the learned dynamics.

Everything is Warp arrays on one ``wp.Tape``: a kernel turns the velocity into the
three input frames, ``wg.step`` (the bundled model) rolls the scene out, and
``wg.arrays.render`` renders every predicted frame into the rig's cameras; an L2 image
loss against target images (rendered from the true push) is differentiated by
``tape.backward`` back to the velocity, which gradient descent updates.

    python examples/tape_push_velocity.py [--device cuda] [--iterations 40] [--test]
"""

from __future__ import annotations

import argparse

import numpy as np
import warp as wp

import warpgs as wg
from warpgs.data.generate import object_mesh, surface_gaussians
from warpgs.data.simulate import SimObject
from warpgs.utils.conventions import FPS

STEPS = 4  # learned steps (video frames) after the push; each is rendered and compared
TRUE_VELOCITY = (1.2, 0.25, 0.0)  # [m/s] the push that made the target images
GUESS = (0.6, -0.2, 0.0)  # [m/s] where the optimisation starts
WIDTH, HEIGHT = 96, 72  # render size of the 4-camera table rig


@wp.kernel
def input_frames(rest: wp.array(dtype=wp.vec3), pushed: wp.array(dtype=wp.float32), velocity: wp.array(dtype=wp.vec3),
                 dt: float, positions: wp.array2d(dtype=wp.vec3)):
    """Frames t-2, t-1, t of Gaussians moving with ``velocity`` (the pushed object) or at rest (the others)."""
    i = wp.tid()
    v = velocity[0] * (dt * pushed[i])
    positions[0, i] = rest[i] - 2.0 * v
    positions[1, i] = rest[i] - v
    positions[2, i] = rest[i]


@wp.kernel
def image_l2(rgb: wp.array3d(dtype=wp.vec3), target: wp.array3d(dtype=wp.vec3), scale: float,
             loss: wp.array(dtype=wp.float32)):
    c, y, x = wp.tid()
    d = rgb[c, y, x] - target[c, y, x]
    wp.atomic_add(loss, 0, wp.dot(d, d) * scale)


@wp.kernel
def descend(velocity: wp.array(dtype=wp.vec3), grad: wp.array(dtype=wp.vec3), lr: float, max_change: float):
    """A gradient step on the (horizontal) push, at most ``max_change`` [m/s] long."""
    d = lr * wp.vec3(grad[0][0], grad[0][1], 0.0)
    length = wp.length(d)
    if length > max_change:
        d = d * (max_change / length)
    velocity[0] = velocity[0] - d


def make_scene(per_object: int):
    """A ball (object 0) and three pins as surface Gaussians; ball membership as a float mask."""
    objects = [SimObject("ball", (0.035,), 0.25, 0.5, (0.9, 0.35, 0.2), (-0.15, 0.0, 0.035))]
    objects += [SimObject("pin", (0.013, 0.033), 0.03, 0.5, (0.3, 0.5, 0.9), (x, y, 0.046))
                for x, y in [(0.0, 0.0), (0.04, -0.025), (0.04, 0.025)]]
    poses = np.tile(np.eye(4), (len(objects), 1, 1))
    poses[:, :3, 3] = [o.position for o in objects]
    return surface_gaussians([object_mesh(o) for o in objects], [o.colour for o in objects], poses, per_object,
                             np.random.default_rng(0))


class Example:
    def __init__(self, per_object: int):
        g = make_scene(per_object)
        self.model = wg.DynamicsModel.from_pretrained().eval().to(str(wp.get_device()))
        self.cameras = wg.Cameras.from_rig("table4", width=WIDTH, height=HEIGHT).to(str(wp.get_device()))
        self.n = len(g)
        self.rest = wp.array(g.means.numpy(), dtype=wp.vec3)
        self.pushed = wp.array((g.object_ids.numpy() == 0).astype(np.float32))
        self.ids = wp.array(g.object_ids.numpy(), dtype=wp.int64)
        q = g.quats.numpy()
        self.rotations = wp.array(np.ascontiguousarray(q[:, [1, 2, 3, 0]]), dtype=wp.quat)  # Warp's x, y, z, w
        self.log_scales = wp.array(g.log_scales.numpy(), dtype=wp.vec3)
        self.logit_opacities = wp.array(g.logit_opacities.numpy(), dtype=wp.float32)
        self.sh = wp.array(g.sh[:, :1].numpy(), dtype=wp.vec3)  # colour only
        self.velocity = wp.array([wp.vec3(*TRUE_VELOCITY)], dtype=wp.vec3, requires_grad=True)
        self.targets = self.forward()
        self.velocity = wp.array([wp.vec3(*GUESS)], dtype=wp.vec3, requires_grad=True)
        self.loss = wp.zeros(1, dtype=wp.float32, requires_grad=True)

    def forward(self) -> list[wp.array]:
        """Velocity -> input frames -> STEPS learned steps, each rendered: the STEPS rgb images."""
        states = [wg.State(wp.zeros((3, self.n), dtype=wp.vec3, requires_grad=True),
                           wp.clone(self.rotations, requires_grad=True), self.ids) for _ in range(STEPS + 1)]
        wp.launch(input_frames, dim=self.n, inputs=[self.rest, self.pushed, self.velocity, 1.0 / FPS],
                  outputs=[states[0].positions])
        images = []
        for a, b in zip(states[:-1], states[1:]):
            wg.step(self.model, a, b)
            rgb, _, _ = wg.arrays.render(b.positions[2], b.rotations, self.log_scales, self.logit_opacities, self.sh,
                                         self.cameras)
            images.append(rgb)
        return images

    def step(self, lr: float, max_change: float) -> float:
        self.loss.zero_()
        tape = wp.Tape()
        with tape:
            for rgb, target in zip(self.forward(), self.targets):
                wp.launch(image_l2, dim=rgb.shape, inputs=[rgb, target, 1.0 / rgb.size], outputs=[self.loss])
        tape.backward(self.loss)
        wp.launch(descend, dim=1, inputs=[self.velocity, self.velocity.grad, lr, max_change])
        tape.zero()
        self.model.zero_grad()  # the model's parameters got gradients too; they stay fixed here
        return float(self.loss.numpy()[0])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--iterations", type=int, default=20)
    p.add_argument("--lr", type=float, default=1e3, help="gradient step on the velocity [m/s per unit loss gradient]")
    p.add_argument("--max-change", type=float, default=0.15, help="longest velocity step per iteration [m/s]")
    p.add_argument("--test", action="store_true", help="a few iterations on a small scene; checks for NaNs")
    a = p.parse_args()
    iterations = 3 if a.test else a.iterations
    with wp.ScopedDevice(a.device):
        ex = Example(per_object=60 if a.test else 200)
        for it in range(iterations):
            decay = 0.85 ** it  # smaller steps as the push is found
            loss = ex.step(a.lr * decay, a.max_change * decay)
            v = ex.velocity.numpy()[0]
            print(f"iteration {it:3d}: image loss {loss:.3e}, velocity ({v[0]:+.3f}, {v[1]:+.3f}) m/s")
            if not np.isfinite(loss) or not np.isfinite(v).all():
                raise SystemExit("the optimisation produced NaN or Inf")
    error = np.linalg.norm(ex.velocity.numpy()[0] - np.array(TRUE_VELOCITY))
    print(f"true velocity ({TRUE_VELOCITY[0]:+.3f}, {TRUE_VELOCITY[1]:+.3f}) m/s; found it within {error:.3f} m/s")


if __name__ == "__main__":
    main()
