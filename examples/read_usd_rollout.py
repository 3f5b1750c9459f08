"""Read a USD rollout written by warpgs back: per-object motion, and a frame rendered again.

    python examples/read_usd_rollout.py newton_push.usd [--frame -1] [--png frame.png]
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

import warpgs as wg


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("path", help="a .usd / .usda / .usdc file from wg.export_usd or python -m warpgs.export")
    p.add_argument("--frame", type=int, default=-1, help="frame to render (default: the last)")
    p.add_argument("--png", default=None, help="write the frame, rendered in every rig camera, to this image")
    a = p.parse_args()
    for r in wg.read_usd(a.path):
        ids = r.hard_object_ids
        print(f"{r.name}: {r.num_frames} frames ({r.input_frames} given), {len(r.gaussians)} Gaussians, "
              f"{int(ids.max()) + 1} objects")
        print("object  start centre [m]          end centre [m]            travelled [m]")
        for k in range(int(ids.max()) + 1):
            start, end = r.positions[0, ids == k].mean(0), r.positions[-1, ids == k].mean(0)
            print(f"{k:6d}  {np.array2string(start.numpy(), precision=3):24s}  "
                  f"{np.array2string(end.numpy(), precision=3):24s}  {float((end - start).norm()):.3f}")
        if a.png and r.cameras is not None:
            rgb = wg.render(r.frame(a.frame), r.cameras).rgb.detach()
            row = (np.concatenate(list(rgb.numpy()), 1) * 255).clip(0, 255).astype(np.uint8)
            if not cv2.imwrite(a.png, cv2.cvtColor(row, cv2.COLOR_RGB2BGR)):
                raise SystemExit(f"could not write {a.png}")
            print(f"wrote {a.png} (frame {a.frame % r.num_frames}, {len(r.cameras)} views)")


if __name__ == "__main__":
    main()
