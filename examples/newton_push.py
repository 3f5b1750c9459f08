"""A newton-simulated ball gives the push, then warpgs.step predicts the collision, in one Warp loop.

newton (SolverXPBD) rolls a ball across the table for the first frames; a Warp
kernel moves the ball's Gaussians with its body transform, straight from newton's
``state.body_q`` into the warpgs.State history. From then on the bundled
learned model (``wg.step``) advances every Gaussian, ball and pins together, one
video frame per step. Everything stays in wp.arrays on the chosen device; the
frames are copied out only at the end, to write a USD rollout (open it in
usdview, or read it back with examples/read_usd_rollout.py).

    python examples/newton_push.py [--device cuda] [--frames 40] [--out newton_push.usd] [--test]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
import warp as wp

import warpgs as wg
from warpgs.data.generate import object_mesh, surface_gaussians
from warpgs.data.simulate import SimObject, SimScene, simulate
from warpgs.utils.bridge import xyzw_to_wxyz
from warpgs.utils.conventions import FPS

PUSH_FRAMES = 3  # frames newton drives the ball before the learned model takes over (wg.step needs 3)
GAUSSIANS_PER_OBJECT = 300  # surface Gaussians per object (the default dataset's density)


@wp.kernel
def follow_bodies(body_q: wp.array(dtype=wp.transform), body: wp.array(dtype=wp.int32),
                  local_positions: wp.array(dtype=wp.vec3), local_rotations: wp.array(dtype=wp.quat),
                  positions: wp.array2d(dtype=wp.vec3), rotations: wp.array(dtype=wp.quat)):
    """Shift the (t-2, t-1, t) history by one frame; Gaussians of a newton body take its new pose, others stay."""
    i = wp.tid()
    positions[0, i] = positions[1, i]
    positions[1, i] = positions[2, i]
    b = body[i]
    if b >= 0:
        X = body_q[b]
        positions[2, i] = wp.transform_point(X, local_positions[i])
        rotations[i] = wp.transform_get_rotation(X) * local_rotations[i]


def make_scene(seed: int = 0):
    """A ball (newton body 0) aimed at a triangle of three pins (Gaussians only, at rest)."""
    rng = np.random.default_rng(seed)
    ball = SimObject("ball", (0.035,), 0.25, 0.5, (0.9, 0.35, 0.2), (-0.18, 0.0, 0.035), (1.2, 0.0, 0.0))
    pins = [SimObject("pin", (0.013, 0.033), 0.03, 0.5, (0.9, 0.9, 0.85), (x, y, 0.046))
            for x, y in [(0.0, 0.0), (0.04, -0.025), (0.04, 0.025)]]
    objects = [ball, *pins]
    poses = np.tile(np.eye(4), (len(objects), 1, 1))
    poses[:, :3, 3] = [o.position for o in objects]
    g = surface_gaussians([object_mesh(o) for o in objects], [o.colour for o in objects], poses,
                          GAUSSIANS_PER_OBJECT, rng)
    return SimScene("bowling", seed, [ball], table_friction=0.5), g, poses[0]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--frames", type=int, default=40, help="video frames in all (newton's push included)")
    p.add_argument("--out", default="newton_push.usd", help="USD rollout to write (.usd, .usda or .usdc); '' for none")
    p.add_argument("--test", action="store_true", help="short run that checks the final state for NaNs")
    a = p.parse_args()
    frames = PUSH_FRAMES + 2 if a.test else a.frames
    with wp.ScopedDevice(a.device):
        device = wp.get_device()
        sim_scene, g, ball_pose = make_scene()
        model = wg.DynamicsModel.from_pretrained().eval().to(a.device)
        state_in = wg.State.from_gaussians(g.to(a.device))
        state_out = state_in.zeros_like()
        # Each Gaussian's newton body (-1: not simulated by newton) and its pose in that body's frame.
        ids = g.object_ids.numpy()
        body = wp.array(np.where(ids == 0, 0, -1).astype(np.int32))
        inv = np.linalg.inv(ball_pose)
        local_x = wp.array((g.means.numpy() @ inv[:3, :3].T + inv[:3, 3]).astype(np.float32), dtype=wp.vec3)
        local_q = wp.clone(state_in.rotations)  # the ball starts unrotated: local = world orientations
        history = []
        sim = simulate(sim_scene, PUSH_FRAMES, device=str(device))
        for frame in range(frames):
            if frame < PUSH_FRAMES:
                _, _, newton_state = next(sim)
                wp.launch(follow_bodies, dim=state_in.num_gaussians,
                          inputs=[newton_state.body_q, body, local_x, local_q, state_in.positions, state_in.rotations])
            else:
                wg.step(model, state_in, state_out)
                state_in, state_out = state_out, state_in
            history.append((wp.clone(state_in.positions[2]), wp.clone(state_in.rotations)))
        positions = torch.stack([wp.to_torch(x) for x, _ in history]).cpu()
        quats = xyzw_to_wxyz(torch.stack([wp.to_torch(q) for _, q in history]).cpu())
    if not bool(torch.isfinite(positions).all()):
        raise SystemExit("the rollout produced NaN or Inf")
    moved = (positions[-1] - positions[0]).norm(dim=1)
    print(f"{frames} frames on {device}: ball moved {float(moved[ids == 0].mean()):.3f} m, "
          f"pins moved {float(moved[ids != 0].mean()):.3f} m")
    if a.out:
        rollout = wg.Rollout(g, positions, quats, wg.Cameras.from_rig("table4"), "newton_push",
                             input_frames=PUSH_FRAMES)
        wg.export_usd(rollout, a.out, fps=FPS)
        print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
