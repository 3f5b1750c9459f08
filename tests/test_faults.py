"""Injected training faults: non-finite steps, damaged or foreign checkpoints, a failing checkpoint write."""

import json

import pytest
import torch
from test_train import tiny_config, tiny_root  # noqa: F401  (the module-scoped dataset fixture)

import warpgs.formats.checkpoint
import warpgs.train.loop
from warpgs.formats.checkpoint import config_hash, load_checkpoint
from warpgs.train import train
from warpgs.utils.locks import LOCK_NAME


def _records(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def _poison(monkeypatch, bad_calls, kind="loss"):
    """Make the training loss (calls made with gradients on) non-finite on the given call numbers."""
    real = warpgs.train.loop.batch_loss
    calls = {"n": 0}

    def faulty(model, samples, cfg):
        out = real(model, samples, cfg)
        if not torch.is_grad_enabled():
            return out  # hard-example scoring
        calls["n"] += 1
        if bad_calls(calls["n"]):
            if kind == "loss":
                return out * float("nan")
            p = next(model.parameters())
            return out + 0.0 * torch.sqrt(p - p).sum()  # finite loss, NaN gradient (d sqrt / dx at 0 is inf)
        return out

    monkeypatch.setattr(warpgs.train.loop, "batch_loss", faulty)


@pytest.mark.parametrize("kind", ["loss", "gradient"])
def test_a_non_finite_step_is_skipped_and_counted(tiny_root, tmp_path, monkeypatch, kind):  # noqa: F811
    _poison(monkeypatch, lambda n: n == 2, kind)
    model = train(tiny_config(tiny_root), tmp_path / "run", progress=False)
    assert all(torch.isfinite(p).all() for p in model.parameters())
    records = _records(tmp_path / "run")
    skipped = [r for r in records if r.get("skipped")]
    assert len(skipped) == 1 and skipped[0]["step"] == 2 and skipped[0]["loss"] is None
    assert [r["skipped_steps"] for r in records if r.get("event") == "epoch_end"] == [1, 1]
    assert load_checkpoint(tmp_path / "run" / "checkpoint.pt", _digest(tmp_path / "run"))["skipped_steps"] == 1


def _digest(run):
    return config_hash(warpgs.train.loop._resumable_config(json.loads((run / "config.json").read_text())))


def test_repeated_non_finite_steps_stop_the_run_with_the_last_checkpoint_intact(tiny_root, tmp_path,  # noqa: F811
                                                                                  monkeypatch):
    _poison(monkeypatch, lambda n: n > 2)  # epoch 1 (steps 1-2) is fine, then every step is NaN
    cfg = tiny_config(tiny_root, epochs=4, max_bad_steps=3)
    with pytest.raises(RuntimeError, match=r"3 steps in a row had a non-finite loss.*checkpoint.*intact"):
        train(cfg, tmp_path / "run", progress=False)
    state = load_checkpoint(tmp_path / "run" / "checkpoint.pt", _digest(tmp_path / "run"))
    # Epoch 2 (two skipped steps, weights untouched) still ended and was saved; epoch 3 hit the limit.
    assert state["epoch"] == 2 and state["skipped_steps"] == 2
    assert all(torch.isfinite(v).all() for v in state["model"].values())
    assert not (tmp_path / "run" / "model.pt").exists()


def test_damaged_edited_or_foreign_checkpoints_are_refused(tiny_root, tmp_path):  # noqa: F811
    cfg = tiny_config(tiny_root, epochs=1)
    train(cfg, tmp_path / "run", progress=False)
    ckpt = tmp_path / "run" / "checkpoint.pt"
    good = ckpt.read_bytes()
    # Truncated file.
    ckpt.write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        train(cfg, tmp_path / "run", resume=True, progress=False)
    # Edited weights under the old checksum.
    ckpt.write_bytes(good)
    state = torch.load(ckpt, weights_only=True)
    first = next(iter(state["model"]))
    state["model"][first] = state["model"][first] + 1.0
    torch.save(state, ckpt)
    with pytest.raises(ValueError, match="checksum mismatch"):
        train(cfg, tmp_path / "run", resume=True, progress=False)
    # A checkpoint from another run's configuration, dropped into this run folder.
    train(tiny_config(tiny_root, epochs=1, optimizer={"lr": 5e-3}), tmp_path / "other", progress=False)
    ckpt.write_bytes((tmp_path / "other" / "checkpoint.pt").read_bytes())
    with pytest.raises(ValueError, match="different configuration"):
        train(cfg, tmp_path / "run", resume=True, progress=False)
    # Not a checkpoint at all.
    torch.save({"model": {}}, ckpt)
    with pytest.raises(ValueError, match="not a warpgs checkpoint"):
        train(cfg, tmp_path / "run", resume=True, progress=False)


def test_a_failed_checkpoint_write_keeps_the_previous_one(tiny_root, tmp_path, monkeypatch):  # noqa: F811
    cfg = tiny_config(tiny_root, epochs=2)
    real_save = torch.save
    saves = {"n": 0}

    def failing_save(obj, f, *args, **kwargs):
        saves["n"] += 1
        if saves["n"] == 2:  # the epoch-2 checkpoint: half a file, then the disk fills up
            with open(f, "wb") as fh:
                fh.write(b"PK\x03\x04 partial")
            raise OSError(28, "No space left on device")
        return real_save(obj, f, *args, **kwargs)

    monkeypatch.setattr(warpgs.formats.checkpoint.torch, "save", failing_save)
    with pytest.raises(OSError, match="No space left"):
        train(cfg, tmp_path / "run", progress=False)
    monkeypatch.setattr(warpgs.formats.checkpoint.torch, "save", real_save)
    state = load_checkpoint(tmp_path / "run" / "checkpoint.pt", _digest(tmp_path / "run"))
    assert state["epoch"] == 1
    assert sorted(p.name for p in (tmp_path / "run").iterdir() if p.name.startswith(".")) == [LOCK_NAME]
    resumed = train(cfg, tmp_path / "run", resume=True, progress=False)  # and the run goes on from epoch 1
    assert all(torch.isfinite(p).all() for p in resumed.parameters())
