"""Learned collision dynamics inside a plain Warp loop: warpgs.step on Warp arrays.

A ball of Gaussians rolls at a row of three pins; the bundled model (trained by
the default `python -m warpgs.train`) advances the scene one video frame per
step, and a Warp kernel of the user's own reads the positions each frame.

    python examples/warp_sim_step.py [--device cuda [--graph]] [--frames 30] [--test]

With --graph each step after the first two replays a CUDA graph (one per direction of
the state swap) instead of launching its ~570 kernels one by one.
"""

from __future__ import annotations

import argparse

import torch
import warp as wp

import warpgs as wg


@wp.kernel
def lowest_point(positions: wp.array2d(dtype=wp.vec3), out: wp.array(dtype=float)):
    """The user's own kernel: the lowest Gaussian height of the current frame (row 2 of the history)."""
    i = wp.tid()
    wp.atomic_min(out, 0, positions[2, i][2])


def scene(device: str) -> wg.State:
    gen = torch.Generator().manual_seed(0)
    objects = [((-0.15, 0.0, 0.035), 0.035, (0.04, 0.0, 0.0))]  # ball: centre, radius, velocity [m / frame]
    objects += [((0.05, y, 0.05), 0.015, (0.0, 0.0, 0.0)) for y in (-0.03, 0.0, 0.03)]
    xs, vs, ids = [], [], []
    for k, (c, r, v) in enumerate(objects):
        d = torch.nn.functional.normalize(torch.randn(300, 3, generator=gen), dim=1)
        scale = torch.tensor([r, r, r if k == 0 else 0.05])
        xs.append(torch.tensor(c) + d * scale)
        vs.append(torch.tensor(v).expand(300, 3))
        ids.append(torch.full((300,), k))
    x, v = torch.cat(xs), torch.cat(vs)
    positions = torch.stack([x - 2 * v, x - v, x])
    quats = torch.tensor([[1.0, 0, 0, 0]]).repeat(len(x), 1)
    return wg.State.from_torch(positions.to(device), quats.to(device), torch.cat(ids).to(device))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--test", action="store_true", help="short run that checks the final state for NaNs")
    p.add_argument("--graph", action="store_true", help="capture the step in a CUDA graph (CUDA only)")
    a = p.parse_args()
    if a.graph and not a.device.startswith("cuda"):
        p.error("--graph: CUDA graphs need --device cuda")
    frames = 3 if a.test else a.frames
    with wp.ScopedDevice(a.device):
        model = wg.DynamicsModel.from_pretrained().eval().to(a.device)
        state_in = scene(a.device)
        state_out = state_in.zeros_like()
        low = wp.zeros(1, dtype=float)
        for frame in range(frames):
            wg.step(model, state_in, state_out, graph=a.graph)
            state_in, state_out = state_out, state_in
            low.fill_(1e9)
            wp.launch(lowest_point, dim=state_in.num_gaussians, inputs=[state_in.positions, low])
            print(f"frame {frame + 1:3d}: lowest Gaussian at z = {low.numpy()[0]:.4f} m")
        final = wp.to_torch(state_in.positions)
        if not bool(torch.isfinite(final).all()):
            raise SystemExit("the rollout produced NaN or Inf")


if __name__ == "__main__":
    main()
