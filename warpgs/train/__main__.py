"""python -m warpgs.train: train the dynamics model by K-step rollouts (paper Sec. 3.6).

    python -m warpgs.train                                   # quick preset on the embedded default data
    python -m warpgs.train --preset paper --data /data/gs_physics --run runs/paper
    python -m warpgs.train --set epochs=10 --set batch_size=2 --resume --run runs/quick
    python -m warpgs.train --preset paper --scenario bowling --run runs/b --resume --stop-after-minutes 8
    torchrun --nproc_per_node=2 -m warpgs.train --preset paper --data /data/gs_physics --run-dir runs/paper

From three input frames the model predicts K frames autoregressively; the loss
is (1/BK) sum (lambda_rend L1(render, image) + lambda_pos Huber(pred, pseudo label)),
rendered over every camera of the frame. Adam with two x0.1 steps; an epoch
samples each scene ``samples_per_scene`` times, uniformly or by hard-example
mining (after each epoch every window is scored and sampled in proportion to
its loss). The run folder holds the resolved config, a checkpoint written
atomically after every epoch and at a ``--stop-after-minutes`` stop
(``--resume`` continues from it exactly, mid-epoch too), a
metrics log (metrics.jsonl and TensorBoard), the final model and its evaluation.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ..utils.cli import add_debug_flag, one_line_errors
from .config import config_from_args
from .loop import train

__all__ = ["main"]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m warpgs.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="quick",
                   help="quick (CPU-sized, default), medium (CPU, 3.5x quick's steps, under 30 min a seed) or paper "
                        "(one scenario per run)")
    p.add_argument("--scenario", default=None, help="train on this scenario only (bowling, cube_stacks)")
    p.add_argument("--config", type=Path, default=None, help="JSON file of TrainConfig fields (nested mappings)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a TrainConfig field, nested with dots: --set optimizer.lr=3e-4 --set model.k=8")
    p.add_argument("--data", default=None, help="dataset root in the scene layout (default: embedded data)")
    p.add_argument("--run-dir", "--run", dest="run", type=Path, default=Path("runs") / "quick",
                   help="run folder (under torchrun spell it --run-dir: torchrun takes --run for its --run-path)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--resume", action="store_true", help="continue the run folder's checkpoint")
    group.add_argument("--overwrite", action="store_true", help="start again in a run folder that holds a checkpoint")
    p.add_argument("--stop-after-minutes", type=float, default=None, metavar="M",
                   help="checkpoint and stop after the first step past M minutes (--resume goes on from there)")
    add_debug_flag(p)
    a = p.parse_args(argv)
    with one_line_errors(p, a.debug):
        cfg = config_from_args(a.preset, a.config, a.set, a.data, a.scenario)
        train(cfg, a.run, resume=a.resume, overwrite=a.overwrite, stop_after_minutes=a.stop_after_minutes)


if __name__ == "__main__":
    main()
