""".npz reading that never executes code and refuses damaged archives with a ValueError.

The released ``obj_poses.npz`` and ``gs_soft_ids_coarse.npz`` hold pickled
dicts as 0-d object arrays. ``np.load(allow_pickle=True)`` would run any code a
hostile file carries; :func:`load_npz` instead unpickles with a restricted
unpickler that admits only dicts, lists, tuples, numbers, strings and numpy
arrays, and refuses anything else with a ``ValueError``.
"""

from __future__ import annotations

import io
import os
import pickle
import zipfile
import zlib
from pathlib import Path

import numpy as np

__all__ = ["load_npz", "safe_loads", "MAX_ARRAY_BYTES"]

MAX_ARRAY_BYTES = 8 << 30  # one array of an .npz, uncompressed (a 1M-Gaussian degree-3 scene is ~250 MB)

# The only globals numpy's own pickles of arrays, scalars and dtypes need.
_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("builtins", "dict"), ("builtins", "list"), ("builtins", "tuple"), ("builtins", "set"),
    ("builtins", "frozenset"), ("builtins", "int"), ("builtins", "float"), ("builtins", "complex"),
    ("builtins", "str"), ("builtins", "bytes"), ("builtins", "bool"),
    ("collections", "OrderedDict"), ("codecs", "encode"),
}


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) in _ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}: only dicts, lists, tuples, numbers, "
                                     f"strings and numpy arrays are allowed")


def safe_loads(data: bytes):
    """Unpickle ``data`` admitting only plain containers, numbers, strings and numpy arrays."""
    return _RestrictedUnpickler(io.BytesIO(data)).load()


def load_npz(path: str | os.PathLike, max_bytes: int = MAX_ARRAY_BYTES) -> dict:
    """Every array of an .npz; object arrays are unpickled with the restricted unpickler
    (a 0-d object array comes back as the object it holds).

    Raises ``ValueError`` naming the file and key for anything else: code objects, arbitrary
    classes, corrupt or truncated archives, and entries over ``max_bytes`` uncompressed (checked
    before reading, so a zip bomb is refused without allocating it).
    """
    path = Path(path)
    out = {}
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, EOFError, NotImplementedError, ValueError) as e:  # NotImplemented: odd versions
        raise ValueError(f"{path}: not a readable .npz archive ({e})") from e
    with archive:
        for info in archive.infolist():
            key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            if info.file_size > max_bytes:
                raise ValueError(f"{path}: key {key!r} is {info.file_size} bytes uncompressed, over the "
                                 f"{max_bytes}-byte limit")
            try:
                with archive.open(info) as f:
                    raw = f.read(max_bytes + 1)
            except (zipfile.BadZipFile, zlib.error, OSError, EOFError, NotImplementedError, ValueError) as e:
                raise ValueError(f"{path}: key {key!r} cannot be read from the archive ({e})") from e
            buf = io.BytesIO(raw)
            try:
                version = np.lib.format.read_magic(buf)
                read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                               else np.lib.format.read_array_header_2_0)
                shape, fortran, dtype = read_header(buf)
            except Exception as e:  # noqa: BLE001  (numpy parses the header with ast: any error is possible)
                raise ValueError(f"{path}: key {key!r} is not a valid .npy array ({type(e).__name__}: {e})") from e
            if dtype.hasobject:
                try:
                    value = safe_loads(raw[buf.tell():])
                    # np.save pickles the whole object array; a 0-d one wraps a single object (a dict).
                    out[key] = value.item() if isinstance(value, np.ndarray) and value.ndim == 0 else value
                except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError,
                        KeyError, MemoryError, RecursionError, UnicodeDecodeError, OverflowError) as e:
                    raise ValueError(f"{path}: key {key!r}: {e}") from e
            else:
                expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
                if len(raw) - buf.tell() < expected:
                    raise ValueError(f"{path}: key {key!r} holds {len(raw) - buf.tell()} bytes of data, its header "
                                     f"says {shape} {dtype} ({expected} bytes)")
                buf.seek(0)
                try:
                    out[key] = np.lib.format.read_array(buf, allow_pickle=False)
                except (ValueError, OSError, EOFError) as e:
                    raise ValueError(f"{path}: key {key!r}: {e}") from e
    return out
