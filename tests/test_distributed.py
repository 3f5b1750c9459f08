"""Data-parallel training: 2 gloo processes under torchrun equal one process with the same global batch."""

import dataclasses
import json
import subprocess
import sys

import pytest
import torch
from test_train import tiny_config, tiny_root  # noqa: F401  (the module-scoped dataset fixture)

import warpgs as wg
from warpgs.train import train
from warpgs.utils.distributed import init_world


def test_two_gloo_ranks_match_one_process(tiny_root, tmp_path):  # noqa: F811
    """Epoch 1 under torchrun, then --resume under torchrun for epoch 2, against one uninterrupted process."""
    cfg = tiny_config(tiny_root, device="cpu")  # global batch 2, HEM and rotation augmentation on, 2 epochs
    config_file = tmp_path / "tiny.json"
    config_file.write_text(json.dumps(dataclasses.asdict(cfg)))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "warpgs.train",
           "--config", str(config_file), "--run-dir", str(tmp_path / "ddp")]
    for extra in (["--set", "epochs=1"], ["--resume"]):
        done = subprocess.run(cmd + extra, capture_output=True, text=True, timeout=900)
        assert done.returncode == 0, done.stderr[-3000:]
    single = train(cfg, tmp_path / "single", progress=False)
    ddp = wg.DynamicsModel.load(tmp_path / "ddp" / "model.pt")
    for (name, a), b in zip(single.state_dict().items(), ddp.state_dict().values()):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5, msg=name)
    # Every rank held identical parameters after every epoch (rank 0 logs the digests it gathered).
    records = [json.loads(line) for line in (tmp_path / "ddp" / "metrics.jsonl").read_text().splitlines()]
    ends = [r for r in records if r.get("event") == "epoch_end"]
    assert len(ends) == cfg.epochs
    assert all(len(r["rank_parameter_digests"]) == 2 and len(set(r["rank_parameter_digests"])) == 1 for r in ends)
    # The same losses were logged (global means over both ranks' windows).
    losses = lambda run: [r["loss"] for r in map(json.loads,  # noqa: E731
                                                 (tmp_path / run / "metrics.jsonl").read_text().splitlines())
                          if "event" not in r]
    assert losses("ddp") == pytest.approx(losses("single"), rel=1e-4)


@pytest.mark.parametrize("env, message", [
    ({"WORLD_SIZE": "2"}, "RANK, LOCAL_RANK, MASTER_ADDR, MASTER_PORT not set"),
    ({"WORLD_SIZE": "2", "RANK": "5", "LOCAL_RANK": "0", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "1"}, "RANK"),
    ({"WORLD_SIZE": "0"}, "WORLD_SIZE"),
])
def test_misconfigured_world_is_refused(monkeypatch, env, message):
    for key in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(key, raising=False)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    with pytest.raises(ValueError, match=message):
        init_world("cpu")


def test_device_names():
    with pytest.raises(ValueError, match="device"):
        init_world("tpu")
    assert init_world("cpu").device == torch.device("cpu") and init_world("cpu").is_main
