"""Bundle a finished run's model as assets/checkpoints/NAME.pt with NAME.json (what produced it).

    python benchmarks/campaign/bundle.py --run runs/study-gpu/bowling/warpgs/seed0 --name bowling \
        --data-spec paper-320-v1 --commit 1a2b3c4 --description "..."

The json holds the description, the scenarios and id mode the model is evaluated with, the commit and
data spec (name, seed) that produced it, and the run's resolved training configuration, so that
``python -m warpgs.eval --checkpoint NAME --data ROOT`` and ``DynamicsModel.from_pretrained(NAME)`` find it.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import warpgs as wg
from warpgs.utils.atomic import atomic_write

CHECKPOINTS = Path(__file__).resolve().parents[2] / "assets" / "checkpoints"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=Path, required=True, help="a finished run folder (config.json, model.pt)")
    p.add_argument("--name", required=True, help="the bundled model's name (file stem)")
    p.add_argument("--data-spec", required=True, help="the benchmark the run trained on, e.g. paper-320-v1")
    p.add_argument("--data-seed", type=int, default=0)
    p.add_argument("--commit", required=True, help="the commit that trained it")
    p.add_argument("--description", required=True)
    a = p.parse_args(argv)
    config_file, model_file = a.run / "config.json", a.run / "model.pt"
    for f in (config_file, model_file):
        if not f.is_file():
            p.error(f"--run: {f} does not exist (the run is not finished)")
    if not a.name.replace("_", "").isalnum():
        p.error(f"--name: expected letters, digits and '_', got {a.name!r}")
    config = json.loads(config_file.read_text())
    wg.DynamicsModel.load(model_file)  # refuses a damaged file before it is bundled
    config.pop("data", None)  # a path on the training machine
    info = {"description": a.description, "scenarios": config["scenarios"], "id_mode": config["id_mode"],
            "commit": a.commit, "data": {"spec": a.data_spec, "seed": a.data_seed}, "train_config": config}
    CHECKPOINTS.mkdir(parents=True, exist_ok=True)
    with atomic_write(CHECKPOINTS / f"{a.name}.pt") as tmp:
        shutil.copyfile(model_file, tmp)
    with atomic_write(CHECKPOINTS / f"{a.name}.json") as tmp:
        tmp.write_text(json.dumps(info, indent=1) + "\n")
    print(f"bundled {model_file} as {CHECKPOINTS / a.name}.pt")


if __name__ == "__main__":
    main()
