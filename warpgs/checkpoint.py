"""Training checkpoints that refuse to be resumed wrongly.

A checkpoint is a plain dict saved with ``torch.save`` and loaded with
``weights_only=True`` (no code runs on load). It carries ``config_hash`` (the
run configuration it belongs to) and ``checksum`` (SHA-256 over every value in
it), so a truncated, corrupted, edited or foreign checkpoint is refused on
``--resume`` with a message saying which. It is written atomically: a failure
while saving leaves the previous checkpoint as it was.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import torch

from .atomic import atomic_write

__all__ = ["config_hash", "digest", "save_checkpoint", "load_checkpoint"]


def config_hash(config: dict) -> str:
    """SHA-256 of a JSON-serialisable configuration (key order does not matter)."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()


def _update(h, value) -> None:
    if isinstance(value, dict):
        h.update(b"{")
        for key in sorted(value, key=str):
            h.update(repr(key).encode())
            _update(h, value[key])
        h.update(b"}")
    elif isinstance(value, (list, tuple)):
        h.update(b"[")
        for v in value:
            _update(h, v)
        h.update(b"]")
    elif isinstance(value, torch.Tensor):
        t = value.detach().cpu().contiguous()
        h.update(f"tensor{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(value, np.ndarray):
        h.update(f"array{value.dtype}{value.shape}".encode())
        h.update(np.ascontiguousarray(value).tobytes())
    else:
        h.update(repr(value).encode())


def digest(value) -> str:
    """SHA-256 of a nested value (dicts, lists, tensors, arrays, scalars), by content."""
    h = hashlib.sha256()
    _update(h, value)
    return h.hexdigest()


def _checksum(state: dict) -> str:
    return digest({k: v for k, v in state.items() if k != "checksum"})


def save_checkpoint(path: str | os.PathLike, state: dict, config_digest: str) -> None:
    """Write ``state`` with its config hash and checksum to ``path``, atomically."""
    payload = {**state, "config_hash": config_digest}
    payload["checksum"] = _checksum(payload)
    with atomic_write(path) as tmp:
        torch.save(payload, tmp)


def load_checkpoint(path: str | os.PathLike, config_digest: str) -> dict:
    """The state saved at ``path``; ValueError if it is unreadable, altered or from another configuration."""
    path = Path(path)
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")  # loading never executes code
    except Exception as e:  # noqa: BLE001  (torch raises many types for a damaged file)
        raise ValueError(f"{path}: not a readable checkpoint (truncated or corrupt?): {type(e).__name__}: {e}") from e
    if not isinstance(state, dict) or "checksum" not in state or "config_hash" not in state:
        raise ValueError(f"{path}: not a warpgs checkpoint (no checksum / config_hash)")
    if _checksum(state) != state["checksum"]:
        raise ValueError(f"{path}: checksum mismatch, the checkpoint was altered or damaged; refusing to resume")
    if state["config_hash"] != config_digest:
        raise ValueError(f"{path}: written by a different configuration (config hash {state['config_hash'][:12]} "
                         f"!= {config_digest[:12]}); refusing to resume")
    return state
