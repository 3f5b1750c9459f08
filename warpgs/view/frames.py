"""The viewer's binary frame format: one rollout as compact little-endian buffers.

Layout (all little-endian)::

    header  (32 bytes): magic b"WGSF", version u32 = 1, frames u32 T, gaussians u32 N, objects u32 M, 3 x u32 0
    static  N x (3 f16 scale [m], 4 u8 rgba colour, u16 object id)          (12 bytes each)
    frames  T x N x (3 f16 position [m], 4 f16 rotation w,x,y,z unit)        (14 bytes each per frame)

float16 keeps positions to ~0.25 mm within a metre of the origin; 300 frames of 100k
Gaussians are 420 MB, read at memory speed on localhost.
"""

from __future__ import annotations

import struct

import numpy as np
import torch

from ..export import Rollout
from ..utils.conventions import SH_C0

__all__ = ["MAGIC", "encode_rollout", "decode_rollout"]

MAGIC = b"WGSF"
VERSION = 1
HEADER = struct.Struct("<4sIIII12x")
STATIC = np.dtype([("scale", "<f2", 3), ("rgba", "u1", 4), ("object", "<u2")])
FRAME = np.dtype([("position", "<f2", 3), ("rotation", "<f2", 4)])


def encode_rollout(rollout: Rollout) -> bytes:
    """The rollout in the viewer's binary format."""
    g = rollout.gaussians.detach().to("cpu")
    n, t = len(g), rollout.num_frames
    ids = rollout.hard_object_ids.cpu().numpy()
    static = np.zeros(n, STATIC)
    static["scale"] = g.scales.numpy()
    colour = np.clip(g.sh[:, 0].numpy() * SH_C0 + 0.5, 0, 1)
    static["rgba"][:, :3] = np.round(colour * 255)
    static["rgba"][:, 3] = np.round(g.opacities.numpy() * 255)
    static["object"] = ids
    frames = np.zeros((t, n), FRAME)
    frames["position"] = rollout.positions.detach().cpu().numpy()
    frames["rotation"] = torch.nn.functional.normalize(rollout.quats.detach().cpu().float(), dim=-1).numpy()
    objects = int(ids.max()) + 1 if n else 0
    return HEADER.pack(MAGIC, VERSION, t, n, objects) + static.tobytes() + frames.tobytes()


def decode_rollout(data: bytes) -> dict:
    """The arrays of an encoded rollout (for tests and tools): scale, rgba, object, position, rotation."""
    if len(data) < HEADER.size:
        raise ValueError(f"data: {len(data)} bytes, shorter than the {HEADER.size}-byte header")
    magic, version, t, n, objects = HEADER.unpack_from(data)
    if magic != MAGIC or version != VERSION:
        raise ValueError(f"data: not a version-{VERSION} warpgs frame buffer (magic {magic!r}, version {version})")
    expected = HEADER.size + n * STATIC.itemsize + t * n * FRAME.itemsize
    if len(data) != expected:
        raise ValueError(f"data: {len(data)} bytes, the header says {expected}")
    static = np.frombuffer(data, STATIC, n, HEADER.size)
    frames = np.frombuffer(data, FRAME, t * n, HEADER.size + n * STATIC.itemsize).reshape(t, n)
    return {"frames": t, "gaussians": n, "objects": objects, "scale": static["scale"], "rgba": static["rgba"],
            "object": static["object"], "position": frames["position"], "rotation": frames["rotation"]}
