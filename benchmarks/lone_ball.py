"""How much of its speed a model lets a ball keep that rolls alone on the table.

    python benchmarks/lone_ball.py --model default_quick --model runs/quick/model.pt [--speed 4 --steps 8]

A ball rolling without slipping, with nothing in reach, keeps its speed (XPBD keeps 0.9994 of it a frame,
docs/results.md): a model that slows it has learned that balls slow, not why. The ball is a sphere of
``--gaussians`` points on its surface (a Fibonacci lattice, radius ``--radius``) resting on the table, its
three input frames rolling along x at ``--speed`` cm a frame. Each model rolls it out ``--steps`` steps;
the table gives its centre's speed at every step and the share of the input speed it keeps at the last.
"""

from __future__ import annotations

import argparse
import math

import torch

import warpgs as wg
from warpgs.model import rollout
from warpgs.model.rotations import matrix_to_quat


def rolling_ball(gaussians: int, radius: float, speed: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Three frames (3, N, 3) [m] of a ball rolling along x at ``speed`` [m / frame], its Gaussians' rotations
    at the last (N, 4) and their object ids (N,)."""
    i = torch.arange(gaussians, dtype=torch.float64) + 0.5
    polar, azimuth = torch.acos(1 - 2 * i / gaussians), math.pi * (1 + 5 ** 0.5) * i
    surface = radius * torch.stack([torch.sin(polar) * torch.cos(azimuth), torch.sin(polar) * torch.sin(azimuth),
                                    torch.cos(polar)], dim=1)
    frames, turn = [], speed / radius  # rolling without slipping along +x turns it about +y
    for k in range(3):
        c, s = math.cos(k * turn), math.sin(k * turn)
        R = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=torch.float64)
        frames.append(surface @ R.T + torch.tensor([k * speed, 0.0, radius], dtype=torch.float64))
    quats = matrix_to_quat(R[None].float()).expand(gaussians, 4).contiguous()
    return torch.stack(frames).float(), quats, torch.ones(gaussians, dtype=torch.long)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", action="append", required=True,
                   help="a bundled model's name or a model.pt file (repeat for several)")
    p.add_argument("--speed", type=float, default=4.0, help="the ball's speed [cm / frame] (default 4)")
    p.add_argument("--radius", type=float, default=4.0, help="its radius [cm] (default 4)")
    p.add_argument("--gaussians", type=int, default=150, help="Gaussians on its surface (default 150)")
    p.add_argument("--steps", type=int, default=8, help="rollout steps (default 8)")
    a = p.parse_args(argv)
    for name, value in (("--speed", a.speed), ("--radius", a.radius)):
        if not value > 0:
            p.error(f"{name}: expected a number > 0, got {value}")
    if a.gaussians < 8 or a.steps < 1:
        p.error(f"--gaussians: expected >= 8, --steps >= 1, got {a.gaussians} and {a.steps}")
    x, q, ids = rolling_ball(a.gaussians, a.radius / 100, a.speed / 100)
    print(f"A ball of {a.gaussians} Gaussians, radius {a.radius:g} cm, rolling alone at {a.speed:g} cm a frame; "
          f"its speed [cm / frame] at each step:\n")
    print("| model | " + " | ".join(str(k + 1) for k in range(a.steps)) + " | speed kept |")
    print("|---|" + "---|" * (a.steps + 1))
    for name in a.model:
        model = wg.DynamicsModel.from_pretrained(name).eval()
        with torch.no_grad():
            predicted, _ = rollout(model, x, q, ids, a.steps)
        centres = torch.cat([x[2:].mean(1), predicted.mean(1)])  # (steps + 1, 3)
        speeds = 100 * (centres[1:, :2] - centres[:-1, :2]).norm(dim=1)
        print(f"| {name} | " + " | ".join(f"{float(v):.2f}" for v in speeds)
              + f" | {float(speeds[-1]) / a.speed:.2f} |")


if __name__ == "__main__":
    main()
