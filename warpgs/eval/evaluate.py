"""python -m warpgs.eval --run DIR [--run DIR2 ...]: rollouts over every test scene and the paper's metrics.

Each test scene is rolled out from its first three frames to its last gs/
frame (scenes with fewer than 4 gs/ frames are skipped). Metrics (docs/architecture.md, "Metrics"):
PSNR / SSIM on every predicted frame and view (prediction rendered on black against
the masked rgb; LPIPS is reported as unavailable: its backbone weights cannot be
fetched here), Chamfer distance [cm] on that last frame (against its own gs/
Gaussians), delta_avg [%] on it too,
pooled over all Gaussians of the split. The trained model is compared with the reference
predictors in one markdown table. For simulated scenes (gt/ present) it adds
object-level physical metrics: per-object position and rotation error over
time and the fraction of pins / cubes whose fallen-or-standing outcome is
right. The run folder gets eval.md, eval.json, videos/<scenario>/<scene>.mp4
(ground truth above prediction, one column per view) and plots/. Several --run
folders (e.g. the same config trained with different seeds) are also summarised
as mean +- std over the runs.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch
from tqdm import tqdm

from ..baselines import REFERENCE_PREDICTORS
from ..core import ops
from ..core.gaussians import Gaussians
from ..core.metrics import chamfer_cm, delta_avg, delta_counts, psnr, ssim
from ..core.raster import render
from ..data import SceneDataset
from ..formats.metrics_log import read_records
from ..model import ROLLOUT_BOUND_M, DynamicsModel, RolloutDiverged, resolve_checkpoint, rollout
from ..utils.atomic import atomic_write

__all__ = ["check_references", "read_run_config", "evaluate_predictor", "evaluate_model", "evaluate_run",
           "evaluate_checkpoint", "markdown_table", "summarize_runs", "EVAL_MIN_GS_FRAMES"]

EVAL_MIN_GS_FRAMES = 4  # three input frames and at least one predicted frame with gs/ Gaussians


def _object_outcomes(scene, gt: dict, g, pred_x, x0) -> dict:
    """Object-level physical metrics from gt/: per-object position / rotation error over time and
    whether each pin or cube's fallen-or-standing outcome is predicted right."""
    ids = g.object_ids if g.object_ids.ndim == 1 else g.object_ids.argmax(1)
    # (3 + steps, M, 4, 4): inputs and predicted frames
    true_poses = torch.from_numpy(gt["poses"][:3 + len(pred_x)]).to(x0.device)
    rel = true_poses[3:] @ torch.linalg.inv(true_poses[0])[None]  # true motion from frame 0
    true_x = torch.einsum("fnij,nj->fni", rel[:, ids, :3, :3].float(), x0) + rel[:, ids, :3, 3].float()
    pos_err, rot_err, correct, judged = [], [], 0, 0
    for m in range(scene.num_objects):
        sel = ids == m
        if int(sel.sum()) < 3:
            continue
        pos_err.append(100 * (pred_x[:, sel] - true_x[:, sel]).norm(dim=-1).mean(1))  # (steps,) cm
        one_segment = torch.zeros(int(sel.sum()), dtype=torch.int64, device=x0.device)
        R_pred = torch.stack([ops.fit_rigid(x0[sel], p[sel], one_segment, 1)[0][0] for p in pred_x])
        R_true = rel[:, m, :3, :3].float()
        cos = ((R_pred.transpose(1, 2) @ R_true).diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2
        rot_err.append(torch.rad2deg(torch.arccos(cos.clamp(-1, 1))))
        kind = str(gt["kinds"][m])
        if kind in ("pin", "cube"):
            start, end_true = true_poses[0, m].float(), true_poses[-1, m].float()
            end_pred = start.clone()
            end_pred[:3, :3] = R_pred[-1] @ start[:3, :3]
            end_pred[:3, 3] = pred_x[-1, sel].mean(0) - (x0[sel].mean(0) - start[:3, 3]) @ R_pred[-1].T
            edge = float(gt["extents"][m][0])

            def fallen(pose):
                if kind == "pin":
                    return bool(pose[2, 2] < 0.7071)  # axis tilted past 45 degrees
                return bool(pose[2, 3] < start[2, 3] - edge / 2)  # dropped by half an edge

            correct += fallen(end_pred) == fallen(end_true)
            judged += 1
    return {"position_error_cm": torch.stack(pos_err).mean(0), "rotation_error_deg": torch.stack(rot_err).mean(0),
            "outcomes_correct": correct, "outcomes_judged": judged}


def _video(path: Path, frames: list) -> None:
    """Frames (H, W, 3) float RGB in [0, 1] -> an mp4, atomically."""
    import cv2

    h, w = frames[0].shape[:2]
    with atomic_write(path) as tmp:
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), 10, (w, h))
        for f in frames:
            writer.write(cv2.cvtColor((f.clamp(0, 1) * 255).byte().numpy(), cv2.COLOR_RGB2BGR))
        writer.release()


def evaluate_predictor(predict, dataset: SceneDataset, progress: bool = False, video_dir: Path | None = None,
                       device: str | torch.device = "cpu", images: bool = True, desc: str = "eval") -> dict:
    """Metrics of ``predict(positions, quats, ids, steps)`` over every scene of ``dataset``.

    Rollouts and rendering run on ``device``. Also per rollout frame: PSNR and, for simulated
    scenes, object-level errors; with ``video_dir`` an mp4 per scene of ground truth (top row)
    above the prediction (bottom row), one column per view. ``images=False`` renders nothing
    (CD, delta_avg and the object metrics only; PSNR and SSIM are None). ``desc`` labels the progress bar.
    ``seconds`` in the result: where the evaluation's wall time went (reading the scenes, the rollouts,
    rendering and scoring the images, the other metrics).
    """
    psnrs, ssims, chamfers, curves, objects, scene_deltas = [], [], [], [], [], []
    diverged: dict[str, dict] = {}
    counts, total = torch.zeros(3, dtype=torch.int64), 0
    seconds = dict.fromkeys(("reading", "rollout", "images", "scoring"), 0.0)
    clock = time.perf_counter()

    def lap(phase: str) -> None:  # wall time: each phase ends in host reads, which wait for the device
        nonlocal clock
        now = time.perf_counter()
        seconds[phase] += now - clock
        clock = now

    for scene in tqdm(dataset.scenes, desc=desc, disable=not progress):
        g = scene.gaussians(0, dataset.id_mode)
        last_gs = scene.num_gs_frames - 1  # the rollout ends on the scene's last gs/ frame
        x, q = scene.moved(g, 0, range(last_gs + 1))
        steps = last_gs - 2
        g_dev, cams = g.to(device), scene.cameras.to(device)
        lap("reading")
        with torch.no_grad():
            try:
                pred_x, pred_q = predict(x[:3].to(device), q[2].to(device), g_dev.object_ids, steps)
            except RolloutDiverged as e:  # scored as the model left it, and named in the report
                pred_x, pred_q = e.padded()
                diverged[scene.name] = {"step": e.step + 1, "extent_m": e.extent}
        lap("rollout")
        video, per_frame = [], []
        for k in range(steps if images else 0):
            with torch.no_grad():  # scored where it was rendered: on a GPU machine SSIM on the CPU cost more
                rgb = render(g_dev.replace(means=pred_x[k], quats=pred_q[k]), cams).rgb
                target = scene.images(3 + k).to(rgb.device)
                p = psnr(rgb, target).cpu()
                psnrs.append(p)
                per_frame.append(float(p.mean()))
                ssims.append(ssim(rgb, target).cpu())
            if video_dir is not None:
                video.append(torch.cat([torch.cat(list(target), 1), torch.cat(list(rgb), 1)], 0).cpu())
        curves.append(per_frame)
        if video_dir is not None and images:
            _video(Path(video_dir) / f"{scene.name}.mp4", video)
        lap("images")
        last = Gaussians.load(scene.files.gaussians(scene.video_frame(last_gs))).means.float()
        chamfers.append(chamfer_cm(pred_x[-1], last.to(pred_x.device)))
        pred_dev, pred_x = pred_x, pred_x.cpu()
        scene_counts = delta_counts(pred_x[-1], x[-1])
        scene_deltas.append(delta_avg(scene_counts, len(g)))
        counts += scene_counts
        total += len(g)
        gt = scene.ground_truth()
        if gt is not None:
            objects.append(_object_outcomes(scene, gt, g_dev, pred_dev, x[0].to(device)))  # fit_rigid on device
        lap("scoring")
    result = {"PSNR": float(torch.cat(psnrs).mean()) if images else None,
              "SSIM": float(torch.cat(ssims).mean()) if images else None, "LPIPS": None,
              "CD": float(torch.tensor(chamfers).mean()), "delta_avg": delta_avg(counts, total),
              "psnr_per_frame": curves, "diverged": diverged,
              "seconds": {phase: round(t, 3) for phase, t in seconds.items()},
              "per_scene": {"CD": [float(c) for c in chamfers], "delta_avg": scene_deltas,
                            "PSNR": [sum(c) / len(c) for c in curves] if images else None}}
    if objects:
        steps = min(len(o["position_error_cm"]) for o in objects)
        for key in ("position_error_cm", "rotation_error_deg"):
            result[f"{key}_per_frame"] = torch.stack([o[key][:steps] for o in objects]).mean(0).tolist()
        judged = sum(o["outcomes_judged"] for o in objects)
        result["outcome_accuracy"] = sum(o["outcomes_correct"] for o in objects) / judged if judged else None
    return result


def _plot(path: Path, rows: dict, key: str, ylabel: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for name, m in rows.items():
        values = m.get(key)
        if values is None:
            continue
        curve = torch.tensor(values, dtype=torch.float64)
        curve = curve.mean(0) if curve.ndim == 2 else curve
        ax.plot(range(1, len(curve) + 1), curve.numpy(), label=name)
    ax.set_xlabel("rollout frame")
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_write(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)


def markdown_table(rows: dict[str, dict]) -> str:
    """Rows of metrics as a table shaped like the paper's: a list over seeds -> mean +- std over seeds; a
    single value -> the value +- the std over test scenes (``per_scene``) where known."""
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
                spread = (m.get("per_scene") or {}).get(key)
                std = f" ± {float(torch.tensor(spread, dtype=torch.float64).std()):.{digits}f}" \
                    if spread and len(spread) > 1 else ""
                cells.append(f"{v:.{digits}f}{std}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _model_description(run_dir: Path) -> str:
    """Which model a run's table shows: its file and, where the run's log has them, its optimizer steps."""
    text = f"{run_dir / 'model.pt'}"
    log = run_dir / "metrics.jsonl"
    if log.is_file():
        steps = [r.get("step", 0) for r in read_records(log)]
        text += f", trained for {max(steps, default=0)} optimizer steps"
    return text


def check_references(references) -> tuple[str, ...]:
    """``references`` as reference predictor names (``REFERENCE_PREDICTORS``), each known; True / False:
    all / none."""
    if isinstance(references, bool):
        return tuple(REFERENCE_PREDICTORS) if references else ()
    references = tuple(references)
    unknown = [name for name in references if name not in REFERENCE_PREDICTORS]
    if unknown:
        raise ValueError(f"references: unknown {unknown}; expected some of {list(REFERENCE_PREDICTORS)}")
    return references


def evaluate_model(model: DynamicsModel, description: str, scenarios, id_mode: str, root: Path, out_dir: Path,
                   progress: bool = True, device: str | torch.device = "cpu", videos: bool = True,
                   references=tuple(REFERENCE_PREDICTORS), split: str | None = None, images: bool = True) -> str:
    """Evaluate ``model`` and the reference predictors named in ``references`` on the test split of every
    scenario under ``root``; writes eval.md / eval.json, plots/ and (with ``videos``) an mp4 per test
    scene into ``out_dir``. ``images=False``: the metrics that need no rendering only (CD, delta_avg,
    outcomes; no PSNR / SSIM, no videos), into eval_metrics.md / eval_metrics.json, so that a full
    evaluation's eval.json (which ``--reuse`` and the summaries over runs read) is never replaced by one
    without PSNR. ``description`` says in the report which model "warpgs
    (trained)" is; ``split`` names the test split in the headings (e.g. "cross-simulator split")."""
    references = check_references(references)
    out_dir = Path(out_dir)
    model = model.eval().to(device)
    results, text = {}, []
    for scenario in scenarios:
        ds = evaluation_split(root, scenario, id_mode)
        video_dir = out_dir / "videos" / scenario if videos and images else None
        rows = {"warpgs (trained)": evaluate_predictor(lambda x, q, i, s: rollout(model, x, q, i, s), ds, progress,
                                                       video_dir=video_dir, device=device, images=images,
                                                       desc=f"{scenario}: warpgs")}
        for name in references:
            rows[name] = evaluate_predictor(REFERENCE_PREDICTORS[name], ds, progress, device=device, images=images,
                                            desc=f"{scenario}: {name}")
        results[scenario] = rows
        if progress:
            print(f"{scenario}: plots into {out_dir / 'plots'}", flush=True)
        for key, label in [("psnr_per_frame", "PSNR [dB]"),
                           ("position_error_cm_per_frame", "object position error [cm]"),
                           ("rotation_error_deg_per_frame", "object rotation error [deg]")][0 if images else 1:]:
            _plot(out_dir / "plots" / f"{scenario}_{key}.png", rows, key, label)
        where = f", {split}" if split else ""
        text += [f"## {scenario} ({len(ds.scenes)} test scenes{where})", "", markdown_table(rows), ""]
        accuracy = {n: m.get("outcome_accuracy") for n, m in rows.items() if m.get("outcome_accuracy") is not None}
        if accuracy:
            text += ["Fallen-or-standing outcome of pins / cubes predicted right (from gt/): "
                     + ", ".join(f"{n} {100 * a:.0f}%" for n, a in accuracy.items()), ""]
        for name, m in rows.items():
            if m.get("diverged"):
                text += [f"{name} diverged on {len(m['diverged'])} of {len(ds.scenes)} scenes (a prediction past "
                         f"{ROLLOUT_BOUND_M:g} m or not finite; scored as it left them): " + ", ".join(
                             f"{scene} at step {d['step']}" for scene, d in m["diverged"].items()), ""]
    text.append(f"warpgs (trained) is {description}, the {model.config.architecture!r} network. LPIPS: n/a (its "
                f"backbone weights are not available offline). ± is the std over test scenes.")
    report = "\n".join(text)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = "eval" if images else "eval_metrics"
    with atomic_write(out_dir / f"{stem}.md") as tmp:
        tmp.write_text(report + "\n")
    with atomic_write(out_dir / f"{stem}.json") as tmp:
        tmp.write_text(json.dumps(results, indent=1))
    return report


def read_run_config(run_dir: Path) -> dict:
    """A run folder's config.json, checked for what evaluation, export and the viewer read from it
    (``data``, ``scenarios``, ``id_mode``: "vote" where a hand-written file leaves it out)."""
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise ValueError(f"run: {run_dir} has no config.json (not a warpgs run folder)")
    try:
        config = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not a JSON file ({e})") from e
    if isinstance(config, dict):
        config.setdefault("id_mode", "vote")
    if not isinstance(config, dict) or not isinstance(config.get("data"), str) or \
            not isinstance(config.get("scenarios"), list) or config.get("id_mode") not in ("vote", "soft"):
        raise ValueError(f"{path}: expected a run's resolved configuration (an object with data: str, "
                         f"scenarios: list and id_mode: 'vote' or 'soft')")
    return config


def evaluate_run(run_dir: Path, data_root: Path | None = None, progress: bool = True,
                 device: str | torch.device = "cpu", videos: bool = True, references=tuple(REFERENCE_PREDICTORS),
                 out_dir: Path | None = None, split: str | None = None, images: bool = True) -> str:
    """Evaluate a run folder's final model on every test split of its scenarios (see :func:`evaluate_model`),
    into ``out_dir`` (default: the run folder)."""
    run_dir = Path(run_dir)
    config = read_run_config(run_dir)
    root = Path(data_root or config["data"])
    model = DynamicsModel.load(run_dir / "model.pt")
    return evaluate_model(model, _model_description(run_dir), config["scenarios"], config["id_mode"], root,
                          out_dir or run_dir, progress, device, videos, references, split, images)


def evaluation_split(root: Path, scenario: str, id_mode: str) -> SceneDataset:
    """The test scenes of ``scenario`` under ``root`` that evaluation reads (at least ``EVAL_MIN_GS_FRAMES``)."""
    return SceneDataset(Path(root), scenario, "test", future=1, id_mode=id_mode, min_gs_frames=EVAL_MIN_GS_FRAMES)


def checkpoint_scenarios(info: dict, scenarios=None) -> list[str]:
    """The scenarios a checkpoint is evaluated on: ``scenarios`` if given, else the ones its description
    (``info``) names, else both."""
    return list(scenarios or info.get("scenarios") or ["bowling", "cube_stacks"])


def evaluate_checkpoint(checkpoint: str, data_root: Path, out_dir: Path, scenarios=None, progress: bool = True,
                        device: str | torch.device = "cpu", split: str | None = None, videos: bool = True,
                        references=tuple(REFERENCE_PREDICTORS), images: bool = True) -> str:
    """Evaluate a bundled model (by name: ``bundled_checkpoints()``) or a model file on ``data_root``.

    A bundled model is evaluated on its own scenario unless ``scenarios`` says otherwise."""
    path, info = resolve_checkpoint(checkpoint)
    scenarios = checkpoint_scenarios(info, scenarios)
    description = f"{path}" + (f" ({info['description']})" if info.get("description") else "")
    return evaluate_model(DynamicsModel.load(path), description, scenarios, info.get("id_mode", "vote"),
                          Path(data_root), out_dir, progress, device, videos, references, split, images)


SUMMARY_KEYS = ("PSNR", "SSIM", "LPIPS", "CD", "delta_avg", "outcome_accuracy")


def summarize_runs(run_dirs: list[Path], folder: str = "") -> str:
    """Mean +- std over runs (e.g. seeds) of every metric in their eval.json (in the run folder, or in its
    subfolder ``folder``: "cross" for the cross-simulator split), as one table per scenario."""
    results = []
    for run in run_dirs:
        path = Path(run) / folder / "eval.json"
        if not path.is_file():
            raise ValueError(f"run: {path} does not exist (evaluate the run first)")
        results.append(json.loads(path.read_text()))
    text = [f"# {len(results)} runs: {', '.join(str(r) for r in run_dirs)}", ""]
    for scenario in results[0]:
        rows: dict[str, dict] = {}
        for res in results:
            for name, metrics in res.get(scenario, {}).items():
                row = rows.setdefault(name, {})
                for key in SUMMARY_KEYS:
                    if metrics.get(key) is not None:
                        row.setdefault(key, []).append(metrics[key])
        text += [f"## {scenario} (mean ± std over {len(results)} runs)", "", markdown_table(rows), ""]
        accuracy = {n: m["outcome_accuracy"] for n, m in rows.items() if m.get("outcome_accuracy")}
        if accuracy:
            text += ["Fallen-or-standing outcome predicted right: " + ", ".join(
                f"{n} {100 * float(torch.tensor(a).mean()):.0f}%" for n, a in accuracy.items()), ""]
    return "\n".join(text)
