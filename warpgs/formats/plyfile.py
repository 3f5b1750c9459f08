"""Minimal PLY reader/writer for point elements (the 3D Gaussian Splatting format).

Only what splat files need: one ``vertex`` element of scalar properties, written
as ``binary_little_endian`` (what 3DGS, gsplat and web splat viewers write) and
read from binary (either endianness) or ascii. Headers and sizes are checked
before anything is allocated, so a truncated or hostile file gets a
``ValueError`` naming the file, never a huge allocation or a hang.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..utils.atomic import atomic_write

__all__ = ["read_ply", "write_ply", "MAX_HEADER_BYTES"]

MAX_HEADER_BYTES = 1 << 16  # a 3DGS header with degree-3 SH is ~1.5 KB

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_NUMPY_TO_PLY = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort",
                 "i4": "int", "u4": "uint", "f4": "float", "f8": "double"}


def write_ply(path: str | os.PathLike, columns: dict[str, np.ndarray], comments: tuple[str, ...] = ()) -> None:
    """Write ``columns`` (name -> (N,) array, all the same N) as a binary PLY vertex element, atomically."""
    if not columns:
        raise ValueError("columns: expected at least one property")
    arrays = {name: np.ascontiguousarray(col) for name, col in columns.items()}
    n = {a.shape for a in arrays.values()}
    if len(n) != 1 or len(next(iter(n))) != 1:
        shapes = {k: a.shape for k, a in arrays.items()}
        raise ValueError(f"columns: expected 1-D arrays of one length, got shapes {shapes}")
    count = next(iter(n))[0]
    fields = []
    for name, a in arrays.items():
        code = a.dtype.str.lstrip("<>=|")
        if code not in _NUMPY_TO_PLY or " " in name:
            raise TypeError(f"columns[{name!r}]: dtype {a.dtype} (or the name) cannot be stored in PLY")
        fields.append((name, "<" + code))
    header = ["ply", "format binary_little_endian 1.0", *[f"comment {c}" for c in comments],
              f"element vertex {count}",
              *[f"property {_NUMPY_TO_PLY[d[1:]]} {name}" for name, d in fields], "end_header"]
    table = np.empty(count, dtype=fields)
    for name, a in arrays.items():
        table[name] = a
    with atomic_write(path) as tmp, open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(table.tobytes())


def read_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read the ``vertex`` element of a PLY file as name -> (N,) array."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(MAX_HEADER_BYTES)
        end = head.find(b"end_header")
        if not head.startswith(b"ply") or end < 0:
            raise ValueError(f"{path}: not a PLY file "
                             f"(no 'ply' magic or no 'end_header' in the first {MAX_HEADER_BYTES} bytes)")
        nl = head.find(b"\n", end)
        if nl < 0:
            raise ValueError(f"{path}: PLY header is not terminated by a newline")
        data_start = nl + 1
        fmt, elements = _parse_header(path, head[:end].decode("ascii", errors="replace"))
        skip = 0
        for name, count, props in elements:
            if name == "vertex":
                break
            if fmt == "ascii" or any(t is None for _, t in props):
                raise ValueError(f"{path}: element {name!r} before 'vertex' cannot be skipped "
                                 "(list properties or ascii)")
            skip += count * int(np.dtype([(p, t) for p, t in props]).itemsize)
        else:
            raise ValueError(f"{path}: PLY file has no 'vertex' element")
        _, count, props = elements[[e[0] for e in elements].index("vertex")]
        if any(t is None for _, t in props):
            raise ValueError(f"{path}: 'vertex' element has list properties, expected scalar properties only")
        endian = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(p, endian + t) for p, t in props])
        f.seek(data_start + skip)
        if fmt == "ascii":
            return _read_ascii(path, f, count, props)
        need = count * dtype.itemsize
        if data_start + skip + need > size:
            raise ValueError(f"{path}: truncated: header declares {count} vertices ({need} bytes), "
                             f"file holds {max(size - data_start - skip, 0)} bytes of data")
        table = np.frombuffer(f.read(need), dtype=dtype, count=count)
    return {p: table[p].astype(table[p].dtype.newbyteorder("=")) for p, _ in props}


def _parse_header(path: Path, text: str):
    lines = [ln.strip() for ln in text.splitlines()[1:]]
    fmt = None
    elements: list[tuple[str, int, list]] = []
    for ln in lines:
        words = ln.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            if len(words) < 2 or words[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise ValueError(f"{path}: unsupported PLY format line {ln!r}")
            fmt = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise ValueError(f"{path}: bad PLY element line {ln!r}")
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise ValueError(f"{path}: PLY property before any element: {ln!r}")
            if len(words) == 3 and words[1] in _PLY_TYPES:
                elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
            elif len(words) == 5 and words[1] == "list":
                elements[-1][2].append((words[4], None))
            else:
                raise ValueError(f"{path}: bad PLY property line {ln!r}")
        else:
            raise ValueError(f"{path}: unknown PLY header line {ln!r}")
    if fmt is None:
        raise ValueError(f"{path}: PLY header has no format line")
    for name, _, props in elements:
        names = [p for p, _ in props]
        if len(set(names)) != len(names):
            raise ValueError(f"{path}: element {name!r} repeats a property name")
    return fmt, elements


def _read_ascii(path: Path, f, count: int, props) -> dict[str, np.ndarray]:
    rows = []
    for i in range(count):
        line = f.readline()
        if not line:
            raise ValueError(f"{path}: truncated: header declares {count} vertices, file ends after {i}")
        values = line.split()
        if len(values) != len(props):
            raise ValueError(f"{path}: vertex {i} has {len(values)} values, expected {len(props)}")
        rows.append(values)
    table = np.asarray(rows, dtype=np.float64).reshape(count, len(props))
    return {p: table[:, j].astype(t) for j, (p, t) in enumerate(props)}
