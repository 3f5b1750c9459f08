"""python -m warpgs.eval --run DIR: rollouts over every test scene and the paper's metrics.

Each test scene is rolled out from its first three frames over its whole
sequence. Metrics (ARCHITECTURE.md): PSNR / SSIM on every predicted frame and
view (prediction rendered on black against the masked rgb; LPIPS is reported as
unavailable: its backbone weights cannot be fetched here), Chamfer distance [cm]
on the last frame with gs/ Gaussians, delta_avg [%] on the last predicted frame
pooled over all Gaussians. The trained model is compared with the reference
predictors in one markdown table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from tqdm import tqdm

from .atomic import atomic_write
from .baselines import REFERENCE_PREDICTORS
from .data import SceneDataset
from .gaussians import Gaussians
from .metrics import chamfer_cm, delta_avg, delta_counts, psnr, ssim
from .model import DynamicsModel, rollout
from .render import render

__all__ = ["evaluate_predictor", "evaluate_run", "markdown_table"]


def evaluate_predictor(predict, dataset: SceneDataset, progress: bool = False) -> dict:
    """Metrics of ``predict(positions, quats, ids, steps)`` over every scene of ``dataset``."""
    psnrs, ssims, chamfers = [], [], []
    counts, total = torch.zeros(3, dtype=torch.int64), 0
    for scene in tqdm(dataset.scenes, desc="eval", disable=not progress):
        g = scene.gaussians(0, dataset.id_mode)
        frames = range(scene.num_frames)
        x, q = scene.moved(g, 0, frames)
        steps = scene.num_frames - 3
        with torch.no_grad():
            pred_x, pred_q = predict(x[:3], q[2], g.object_ids, steps)
        for k in range(steps):
            out = render(g.replace(means=pred_x[k], quats=pred_q[k]), scene.cameras)
            target = scene.images(3 + k)
            psnrs.append(psnr(out.rgb, target))
            ssims.append(ssim(out.rgb, target))
        last_gs = len(scene.gs_frames) - 1
        chamfers.append(chamfer_cm(pred_x[last_gs - 3], Gaussians.load(scene.path / "gs" / str(last_gs) /
                                                                         "params_coarse.npz").means))
        counts += delta_counts(pred_x[-1], x[-1])
        total += len(g)
    return {"PSNR": float(torch.cat(psnrs).mean()), "SSIM": float(torch.cat(ssims).mean()), "LPIPS": None,
            "CD": float(torch.tensor(chamfers).mean()), "delta_avg": delta_avg(counts, total)}


def markdown_table(rows: dict[str, dict]) -> str:
    """Rows of metrics (mean, or a list over seeds -> mean +- std) as a table shaped like the paper's."""
    cols = [("PSNR", "PSNR ↑", 2), ("SSIM", "SSIM ↑", 3), ("LPIPS", "LPIPS ↓", 3), ("CD", "CD [cm] ↓", 2),
            ("delta_avg", "δ_avg [%] ↑", 2)]
    lines = ["| Method | " + " | ".join(c[1] for c in cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, m in rows.items():
        cells = []
        for key, _, digits in cols:
            v = m.get(key)
            if v is None:
                cells.append("n/a")
            elif isinstance(v, (list, tuple)):
                t = torch.tensor(v, dtype=torch.float64)
                std = float(t.std()) if len(t) > 1 else 0.0
                cells.append(f"{float(t.mean()):.{digits}f} ± {std:.{digits}f}")
            else:
                cells.append(f"{v:.{digits}f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def evaluate_run(run_dir: Path, data_root: Path | None = None, progress: bool = True) -> str:
    """Evaluate the run's final model and the reference predictors on every test split; writes eval.md / eval.json."""
    run_dir = Path(run_dir)
    config = json.loads((run_dir / "config.json").read_text())
    root = Path(data_root or config["data"])
    model = DynamicsModel.load(run_dir / "model.pt").eval()
    results, text = {}, []
    for scenario in config["scenarios"]:
        ds = SceneDataset(root, scenario, "test", future=1, id_mode=config["id_mode"])
        rows = {"warpgs (trained)": evaluate_predictor(lambda x, q, i, s: rollout(model, x, q, i, s), ds, progress)}
        for name, fn in REFERENCE_PREDICTORS.items():
            rows[name] = evaluate_predictor(fn, ds)
        results[scenario] = rows
        text += [f"## {scenario} ({len(ds.scenes)} test scenes)", "", markdown_table(rows), ""]
    text.append("LPIPS: n/a (its backbone weights are not available offline).")
    report = "\n".join(text)
    with atomic_write(run_dir / "eval.md") as tmp:
        tmp.write_text(report + "\n")
    with atomic_write(run_dir / "eval.json") as tmp:
        tmp.write_text(json.dumps(results, indent=1))
    return report


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=Path, required=True, help="a run folder written by python -m warpgs.train")
    p.add_argument("--data", type=Path, default=None, help="dataset root (default: the run's)")
    a = p.parse_args(argv)
    print(evaluate_run(a.run, a.data))


if __name__ == "__main__":
    main()
