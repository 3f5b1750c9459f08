"""Train a model and export one test scene's predicted rollout to USD, in a few lines.

    python examples/train_and_export.py [--data DIR] [--run runs/example] [--out rollout.usd] [--test]

Without --data it trains on the embedded default dataset (built on first use);
--test trains one tiny epoch on a freshly generated two-scene dataset instead.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import warpgs as wg
from warpgs.data.generate import generate_dataset
from warpgs.train import PRESETS, TrainConfig, train
from warpgs.utils.typed_config import build


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=None, help="dataset root in the scene layout (default: embedded data)")
    p.add_argument("--run", type=Path, default=Path("runs") / "example")
    p.add_argument("--out", type=Path, default=Path("rollout.usd"))
    p.add_argument("--test", action="store_true", help="one tiny epoch on a generated two-scene dataset")
    a = p.parse_args()
    settings = dict(PRESETS["quick"], data=a.data)
    if a.test:
        a.data = tempfile.mkdtemp(prefix="warpgs-example-")
        for split in ("train", "test"):
            generate_dataset(Path(a.data), "bowling", split, scenes=1, width=64, height=48, num_frames=6,
                             gaussians_per_object=60)
        settings.update(data=a.data, scenarios=("bowling",), epochs=1, samples_per_scene=1, evaluate=False,
                        validation_scenes=0)

    model = train(build(TrainConfig, settings), a.run, overwrite=True)
    root = settings["data"] or wg.data.default_dataset_root()
    scene = wg.data.SceneDataset(root, "bowling", "test").scenes[0]
    wg.export_usd(wg.Rollout.predict(model, scene), a.out)
    print(f"wrote {a.out}: {scene.name}, {scene.num_frames} frames")


if __name__ == "__main__":
    main()
