"""Training checkpoints that refuse to be resumed wrongly.

A checkpoint is a plain dict saved with ``torch.save`` and loaded with
``weights_only=True`` (no code runs on load). It carries ``config_hash`` (the
run configuration it belongs to) and ``checksum`` (SHA-256 over every value in
it), so a truncated, corrupted, edited or foreign checkpoint is refused on
``--resume`` with a message saying which. It is written atomically: a failure
while saving leaves the previous checkpoint as it was.

A model file (``DynamicsModel.save``) stores its config beside its weights; the
config decides how large a model is built, so :func:`check_model_checkpoint`
holds it to ``MAX_MODEL_WIDTH`` / ``MAX_MODEL_LAYERS`` and to the weights the
file actually holds before any module is allocated.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..utils.atomic import atomic_write

__all__ = ["config_hash", "digest", "save_checkpoint", "load_checkpoint", "check_model_checkpoint",
           "MAX_MODEL_WIDTH", "MAX_MODEL_LAYERS"]

MAX_MODEL_WIDTH = 4096  # any feature or hidden width a stored model config may ask for (the paper's largest: 256)
MAX_MODEL_LAYERS = 16  # hidden layers of one MLP, and GS-Dynamics propagation steps (each has its own MLPs)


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


_HIDDEN_LAYERS = ("kernel_hidden", "head_hidden")  # config fields listing one MLP's hidden widths


def _model_sizes(config) -> dict[str, tuple]:
    """The config fields that size a model's layers, each as a tuple."""
    sizes = {name: getattr(config, name) for name in ("widths", "c_mid", *_HIDDEN_LAYERS)}
    baseline = config.gs_dynamics if isinstance(config.gs_dynamics, dict) else {}  # else refused by build()
    sizes.update({f"gs_dynamics.{name}": v for name, v in baseline.items() if name in ("hidden", "steps")})
    return {name: tuple(v) if isinstance(v, (list, tuple)) else (v,) for name, v in sizes.items()}


def check_model_checkpoint(path: str | os.PathLike, config, state_dict, build: Callable[[], nn.Module]) -> None:
    """Refuse a model file whose ``config`` (its ``ModelConfig``) asks for a model over the limits, or
    for other weights than ``state_dict`` holds, before any module is allocated.

    ``build()`` makes the model; it is called on torch's meta device, which allocates nothing, to
    compare every parameter and buffer shape with the file's. ValueError naming the file and the
    field (or weight) and the limit.
    """
    for name, values in _model_sizes(config).items():
        if name in _HIDDEN_LAYERS and len(values) > MAX_MODEL_LAYERS:
            raise ValueError(f"{path}: config field {name!r} asks for {len(values)} hidden layers, over "
                             f"MAX_MODEL_LAYERS = {MAX_MODEL_LAYERS}")
        limit, limit_name = ((MAX_MODEL_LAYERS, "MAX_MODEL_LAYERS") if name == "gs_dynamics.steps"
                             else (MAX_MODEL_WIDTH, "MAX_MODEL_WIDTH"))
        for v in values:
            if isinstance(v, (int, float)) and v > limit:
                raise ValueError(f"{path}: config field {name!r} asks for {v}, over {limit_name} = {limit}")
    if not isinstance(state_dict, dict) or not all(isinstance(t, torch.Tensor) for t in state_dict.values()):
        raise ValueError(f"{path}: 'state_dict' is not a dict of tensors")
    try:
        with torch.device("meta"):
            expected = {key: tuple(t.shape) for key, t in build().state_dict().items()}
    except (ValueError, TypeError) as e:  # the config's own checks, e.g. of the gs_dynamics fields
        raise ValueError(f"{path}: config: {e}") from e
    missing = sorted(set(expected) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(expected))
    if missing or unexpected:
        raise ValueError(f"{path}: its weights do not match its config's model (missing {missing[:3]}, "
                         f"unexpected {unexpected[:3]})")
    for key, shape in expected.items():
        if tuple(state_dict[key].shape) != shape:
            raise ValueError(f"{path}: weight {key!r} is {tuple(state_dict[key].shape)} in the file, its config's "
                             f"model has {shape}")
