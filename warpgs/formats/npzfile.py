""".npz reading that never executes code and never allocates more than a file holds.

The released ``obj_poses.npz`` and ``gs_soft_ids_coarse.npz`` hold pickled
dicts as 0-d object arrays. ``np.load(allow_pickle=True)`` would run any code a
hostile file carries; :func:`load_npz` instead unpickles with a restricted
unpickler that admits only dicts, lists, tuples, numbers, strings and numpy
arrays, and refuses anything else with a ``ValueError``.

Every array is sized before it is allocated: a plain entry from its .npy header
(shape x dtype), a pickled one from the bytes its pickle carries (numpy's
pickles build an empty placeholder array, then fill it in ``__setstate__`` from
the data that follows; any other shape, or a state whose data does not match its
shape, is refused). Limits: ``MAX_ARRAY_BYTES`` per array and
``MAX_NPZ_BYTES`` for a whole file, checked before anything is read, against
sizes the archive can back with data: an entry's uncompressed size is at most
``DEFLATE_MAX_RATIO`` times its compressed bytes, and a header's shape x dtype
at most the entry's size.
"""

from __future__ import annotations

import io
import math
import os
import pickle
import struct
import zipfile
import zlib
from pathlib import Path

import numpy as np

__all__ = ["load_npz", "safe_loads", "MAX_ARRAY_BYTES", "MAX_NPZ_BYTES", "MAX_HEADER_BYTES", "DEFLATE_MAX_RATIO"]

MAX_ARRAY_BYTES = 2 << 30  # one array, in memory (a 1M-Gaussian degree-3 scene's largest, sh, is ~190 MB)
MAX_NPZ_BYTES = 4 << 30  # all arrays of one .npz together, in memory
MAX_HEADER_BYTES = 10000  # a .npy header's text (numpy's own default limit)
DEFLATE_MAX_RATIO = 1032  # deflate's largest expansion (258-byte matches in ~2 bits): a bound on any entry
_READ_CHUNK = 1 << 20  # bytes copied at a time from the archive into an array's buffer

_ARRAY_TYPE = ("numpy", "ndarray")
_RECONSTRUCT = {("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct")}
# The only globals numpy's own pickles of arrays, scalars and dtypes need.
_ALLOWED = _RECONSTRUCT | {
    _ARRAY_TYPE, ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"), ("numpy", "dtype"),
    ("builtins", "dict"), ("builtins", "list"), ("builtins", "tuple"), ("builtins", "set"),
    ("builtins", "frozenset"), ("builtins", "int"), ("builtins", "float"), ("builtins", "complex"),
    ("builtins", "str"), ("builtins", "bytes"), ("builtins", "bool"),
    ("collections", "OrderedDict"), ("codecs", "encode"),
}


class _ArrayType:
    """What ``numpy.ndarray`` unpickles to: only numpy's ``_reconstruct`` may use it, so a pickle
    cannot call ``ndarray(shape)`` (REDUCE, NEWOBJ) for an uninitialised array of any size."""

    def __repr__(self) -> str:
        return "numpy.ndarray"


def _checked_bytes(*args):
    """``bytes`` for what protocol-2 pickles need; ``bytes(n)`` would allocate n zero bytes from a few."""
    if args and isinstance(args[0], int):
        raise pickle.UnpicklingError("refusing bytes(n): a pickle may only carry bytes it holds")
    return bytes(*args)


def _nbytes(shape: tuple, dtype: np.dtype) -> int:
    """Bytes of an array of ``shape`` and ``dtype`` (Python ints: no overflow)."""
    return math.prod(shape) * dtype.itemsize


def _valid_shape(shape) -> bool:
    return isinstance(shape, tuple) and all(isinstance(d, int) and not isinstance(d, bool) and d >= 0
                                            for d in shape)


class _RestrictedUnpickler(pickle._Unpickler):  # the Python unpickler: its BUILD can be checked
    """Admits only :data:`_ALLOWED` globals; arrays are built from the data the pickle carries, within
    ``max_bytes`` in all."""

    dispatch = dict(pickle._Unpickler.dispatch)

    def __init__(self, file, max_bytes: int):
        super().__init__(file)
        self.bytes_left = max_bytes

    def find_class(self, module: str, name: str):
        if (module, name) not in _ALLOWED:
            raise pickle.UnpicklingError(f"refusing to load {module}.{name}: only dicts, lists, tuples, numbers, "
                                         f"strings and numpy arrays are allowed")
        if (module, name) == _ARRAY_TYPE:
            return _ArrayType()
        if (module, name) == ("builtins", "bytes"):
            return _checked_bytes
        if (module, name) in _RECONSTRUCT:
            return self._placeholder(super().find_class(module, name))
        return super().find_class(module, name)

    @staticmethod
    def _placeholder(reconstruct):
        def placeholder(subtype, shape, dtype):
            # ndarray.__reduce__ always starts from an empty (0,) array that __setstate__ then fills.
            if not isinstance(subtype, _ArrayType) or shape != (0,):
                raise pickle.UnpicklingError(f"refusing _reconstruct(ndarray, {shape!r}): numpy's pickles start "
                                             f"from an empty (0,) array that __setstate__ fills from the data "
                                             f"they carry")
            return reconstruct(np.ndarray, shape, dtype)
        return placeholder

    def load_build(self):
        inst, state = self.stack[-2], self.stack[-1]
        if isinstance(inst, np.ndarray):
            self._check_array_state(state)
        super().load_build()

    dispatch[pickle.BUILD[0]] = load_build

    def _check_array_state(self, state) -> None:
        """``ndarray.__setstate__``'s state: (version, shape, dtype, fortran, data) whose data fills
        exactly ``shape`` (numpy itself would allocate ``shape`` first, or crash on a short list)."""
        if not (isinstance(state, tuple) and len(state) == 5):
            raise pickle.UnpicklingError("an array's pickled state is not (version, shape, dtype, fortran, data)")
        _, shape, dtype, _, data = state
        if not (_valid_shape(shape) and isinstance(dtype, np.dtype)):
            raise pickle.UnpicklingError(f"an array's pickled shape {shape!r} or dtype {dtype!r} is invalid")
        count = math.prod(shape)
        if dtype.hasobject:
            if dtype != np.dtype(object) or not isinstance(data, list) or len(data) != count:
                raise pickle.UnpicklingError(f"a pickled object array of shape {shape} holds "
                                             f"{len(data) if isinstance(data, list) else 'no'} list of objects")
            nbytes = count * dtype.itemsize
        else:
            nbytes = _nbytes(shape, dtype)
            if not isinstance(data, bytes) or len(data) != nbytes:
                held = len(data) if isinstance(data, (bytes, str)) else type(data).__name__
                raise pickle.UnpicklingError(f"a pickled array of shape {shape} {dtype} needs {nbytes} bytes, "
                                             f"its pickle holds {held}")
        if nbytes > self.bytes_left:
            raise pickle.UnpicklingError(f"a pickled array of shape {shape} {dtype} ({nbytes} bytes) is over the "
                                         f"limit: {self.bytes_left} bytes left of MAX_ARRAY_BYTES / MAX_NPZ_BYTES")
        self.bytes_left -= nbytes


def safe_loads(data: bytes, max_bytes: int = MAX_ARRAY_BYTES):
    """Unpickle ``data`` admitting only plain containers, numbers, strings and numpy arrays, whose arrays
    hold at most ``max_bytes`` together; ``pickle.UnpicklingError`` for anything else."""
    return _RestrictedUnpickler(io.BytesIO(data), max_bytes).load()


def _read_exactly(f, count: int, what: str) -> bytes:
    data = f.read(count)
    if len(data) != count:
        raise ValueError(f"{what} is truncated ({len(data)} of {count} bytes)")
    return data


def _read_header(f) -> tuple[tuple, bool, np.dtype]:
    """(shape, fortran_order, dtype) from a .npy stream, whose header length is checked before it is read."""
    magic = _read_exactly(f, np.lib.format.MAGIC_LEN, "the .npy magic")
    version = np.lib.format.read_magic(io.BytesIO(magic))
    length_format = "<H" if version == (1, 0) else "<I"
    length_bytes = _read_exactly(f, struct.calcsize(length_format), "the .npy header length")
    length = struct.unpack(length_format, length_bytes)[0]
    if length > MAX_HEADER_BYTES:
        raise ValueError(f"the .npy header is {length} bytes, over MAX_HEADER_BYTES = {MAX_HEADER_BYTES}")
    header = io.BytesIO(magic + length_bytes + _read_exactly(f, length, "the .npy header"))
    np.lib.format.read_magic(header)
    read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    return read(header)


def _read_array(f, shape: tuple, fortran: bool, dtype: np.dtype) -> np.ndarray:
    """The array data after a header, read in chunks into one buffer of exactly its size (checked by the caller)."""
    nbytes = _nbytes(shape, dtype)
    buffer = np.empty(nbytes, np.uint8)
    filled = 0
    while filled < nbytes:
        chunk = f.read(min(_READ_CHUNK, nbytes - filled))
        if not chunk:
            raise ValueError(f"holds {filled} bytes of data, its header says {shape} {dtype} ({nbytes} bytes)")
        buffer[filled:filled + len(chunk)] = np.frombuffer(chunk, np.uint8)
        filled += len(chunk)
    array = np.frombuffer(buffer, dtype=dtype, count=math.prod(shape))
    return array.reshape(shape[::-1]).transpose() if fortran else array.reshape(shape)


_ARCHIVE_ERRORS = (zipfile.BadZipFile, zlib.error, OSError, EOFError, NotImplementedError)


def _check_declared_sizes(path: Path, infos: list, max_bytes: int, max_total_bytes: int) -> None:
    """Every entry's uncompressed size backed by the archive's bytes and within the limits (nothing read yet)."""
    archive_bytes = path.stat().st_size
    for info in infos:
        key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            raise ValueError(f"{path}: key {key!r} uses zip compression method {info.compress_type}; numpy writes "
                             f"only stored or deflated entries")
        if info.compress_size > archive_bytes:
            raise ValueError(f"{path}: key {key!r} claims {info.compress_size} compressed bytes, the file has "
                             f"{archive_bytes}")
        most = info.compress_size * (1 if info.compress_type == zipfile.ZIP_STORED else DEFLATE_MAX_RATIO)
        if info.file_size > most:
            raise ValueError(f"{path}: key {key!r} claims {info.file_size} bytes uncompressed from "
                             f"{info.compress_size} compressed bytes, more than they can hold (at most {most})")
        if info.file_size > max_bytes:
            raise ValueError(f"{path}: key {key!r} is {info.file_size} bytes uncompressed, over the "
                             f"{max_bytes}-byte limit of one array (MAX_ARRAY_BYTES)")
    declared = sum(info.file_size for info in infos)
    if declared > max_total_bytes:
        raise ValueError(f"{path}: its entries are {declared} bytes uncompressed, over the {max_total_bytes}-byte "
                         f"limit of one file (MAX_NPZ_BYTES)")


def load_npz(path: str | os.PathLike, max_bytes: int | None = None, max_total_bytes: int | None = None) -> dict:
    """Every array of an .npz; object arrays are unpickled with the restricted unpickler
    (a 0-d object array comes back as the object it holds).

    Raises ``ValueError`` naming the file and key for anything else: code objects, arbitrary
    classes, corrupt or truncated archives, and arrays over ``max_bytes`` (default
    ``MAX_ARRAY_BYTES``) or all of them over ``max_total_bytes`` (default ``MAX_NPZ_BYTES``)
    in memory. Sizes are checked against what the archive and each header declare, and those
    against the bytes the file holds, before anything is allocated, so a zip bomb or a lying
    header is refused without allocating it.
    """
    path = Path(path)
    max_bytes = MAX_ARRAY_BYTES if max_bytes is None else max_bytes
    max_total_bytes = MAX_NPZ_BYTES if max_total_bytes is None else max_total_bytes
    out = {}
    try:
        archive = zipfile.ZipFile(path)
    except (*_ARCHIVE_ERRORS, ValueError) as e:  # NotImplemented: odd versions
        raise ValueError(f"{path}: not a readable .npz archive ({e})") from e
    with archive:
        infos = archive.infolist()
        _check_declared_sizes(path, infos, max_bytes, max_total_bytes)
        left = max_total_bytes
        for info in infos:
            key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            try:
                with archive.open(info) as f:
                    out[key], used = _read_entry(path, key, f, info.file_size, min(max_bytes, left))
            except _ARCHIVE_ERRORS as e:
                raise ValueError(f"{path}: key {key!r} cannot be read from the archive ({e})") from e
            left -= used
    return out


def _read_entry(path: Path, key: str, f, entry_bytes: int, limit: int):
    """One .npy entry's value and the bytes it takes (a pickled one's arrays: at most ``limit``);
    ValueError naming file and key."""
    try:
        shape, fortran, dtype = _read_header(f)
    except _ARCHIVE_ERRORS:
        raise
    except Exception as e:  # noqa: BLE001  (numpy parses the header with ast: any error is possible)
        raise ValueError(f"{path}: key {key!r} is not a valid .npy array ({type(e).__name__}: {e})") from e
    if dtype.hasobject:
        return _load_pickled(path, key, f.read(limit + 1), shape, dtype, limit)
    # Within the data the entry declares, so within the limits its declared size was checked against.
    nbytes = _nbytes(shape, dtype)
    data_bytes = entry_bytes - f.tell()
    if nbytes > data_bytes:
        raise ValueError(f"{path}: key {key!r} holds {data_bytes} bytes of data, its header says {shape} {dtype} "
                         f"({nbytes} bytes)")
    if dtype.itemsize == 0:
        raise ValueError(f"{path}: key {key!r}: dtype {dtype} has elements of 0 bytes")
    try:
        return _read_array(f, shape, fortran, dtype), nbytes
    except ValueError as e:
        raise ValueError(f"{path}: key {key!r} {e}") from e


def _load_pickled(path: Path, key: str, raw: bytes, shape: tuple, dtype: np.dtype, limit: int):
    """A pickled object array's value (a 0-d one: the object it holds) and the bytes its arrays take."""
    unpickler = _RestrictedUnpickler(io.BytesIO(raw), limit)
    try:
        value = unpickler.load()
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError,
            MemoryError, RecursionError, UnicodeDecodeError, OverflowError, struct.error) as e:
        raise ValueError(f"{path}: key {key!r}: {e}") from e
    if not isinstance(value, np.ndarray) or value.shape != shape or value.dtype != dtype:
        got = f"{value.shape} {value.dtype}" if isinstance(value, np.ndarray) else type(value).__name__
        raise ValueError(f"{path}: key {key!r}: its header says an array of {shape} {dtype}, its pickle holds {got}")
    # np.save pickles the whole object array; a 0-d one wraps a single object (a dict).
    return (value.item() if value.ndim == 0 else value), limit - unpickler.bytes_left
