"""python -m warpgs.export --run DIR --scene NAME --out rollout.usd: a trained model's rollout as USD.

The run's final model (model.pt, else its latest checkpoint) rolls each named scene
out from its first three frames over the scene's whole sequence; the scenes are
looked up in the test, then the train split of every scenario the run trained on.
With --ply-dir every frame is also written as a standard 3DGS .ply.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ..data import Scene
from ..eval import read_run_config
from ..model import DynamicsModel
from ..utils.cli import add_debug_flag, one_line_errors
from .ply import export_ply_frames
from .rollout import Rollout
from .usd import SUFFIXES as USD_SUFFIXES
from .usd import export_usd


def find_scene(root: Path, scenarios: list[str], name: str) -> Scene:
    """The scene folder ``name`` in ``root/<scenario>/{test,train}/``."""
    for split in ("test", "train"):
        for scenario in scenarios:
            folder = root / scenario / split / name
            if folder.is_dir():
                return Scene(folder)
    raise ValueError(f"scene: no {name!r} under {root}/{{{','.join(scenarios)}}}/{{test,train}}/")


def load_run_model(run_dir: Path) -> DynamicsModel:
    if (run_dir / "model.pt").is_file():
        return DynamicsModel.load(run_dir / "model.pt")
    raise ValueError(f"run: {run_dir} has no model.pt (has training finished? python -m warpgs.train --resume)")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m warpgs.export", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=Path, required=True, help="a run folder written by python -m warpgs.train")
    p.add_argument("--scene", action="append", required=True, help="scene folder name (repeat for several)")
    p.add_argument("--out", type=Path, required=True, help="output stage: .usd, .usdc or .usda")
    p.add_argument("--data", type=Path, default=None, help="dataset root (default: the run's)")
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--steps", type=int, default=None, help="predicted frames (default: the scene's length - 3)")
    p.add_argument("--ply-dir", type=Path, default=None, help="also write <dir>/<scene>/frame_XXXX.ply")
    add_debug_flag(p)
    a = p.parse_args(argv)
    with one_line_errors(p, a.debug):
        _export(a)


def _export(a) -> None:
    if a.steps is not None and a.steps < 1:
        raise ValueError(f"--steps: expected an int >= 1 (predicted frames), got {a.steps}")
    if a.out.suffix.lower() not in USD_SUFFIXES:
        raise ValueError(f"--out: {a.out}: expected a {', '.join(USD_SUFFIXES)} file")
    config = read_run_config(a.run)
    root = Path(a.data or config["data"])
    model = load_run_model(a.run)
    rollouts = []
    for name in a.scene:
        scene = find_scene(root, config["scenarios"], name)
        past = (a.steps or 0) + 3 - scene.num_frames
        if past > 0:
            print(f"note: --steps {a.steps} runs {past} frames past the last of {name}'s {scene.num_frames} frames "
                  f"(predictions with no data to compare)")
        rollouts.append(Rollout.predict(model, scene, config["id_mode"], a.steps))
    start = time.perf_counter()
    export_usd(rollouts, a.out, fps=a.fps)
    frames = sum(r.num_frames for r in rollouts)
    print(f"wrote {a.out} ({len(rollouts)} scene(s), {frames} frames) in {time.perf_counter() - start:.1f} s")
    if a.ply_dir is not None:
        for r in rollouts:
            export_ply_frames(r, a.ply_dir / r.name, progress=True)
        print(f"wrote per-frame .ply under {a.ply_dir}")


if __name__ == "__main__":
    main()
