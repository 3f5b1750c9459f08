"""Atomic file writes: a file is either its old version or the complete new one.

Every writer in warpgs goes through :func:`atomic_write`, so an interrupted run
(Ctrl-C, out of disk, a killed job) never leaves a truncated checkpoint, scene
or export behind. The file gets the mode a plain ``open(path, "w")`` would give
it: an existing file's own mode, else 0666 less the umask (so runs on shared
storage stay readable to the group the umask allows).
"""

from __future__ import annotations

import contextlib
import os
import secrets
import stat
from pathlib import Path
from typing import Iterator

__all__ = ["atomic_write"]


_TEMP_NAME_TRIES = 100  # random temporary names tried before giving up (as tempfile.mkstemp)


def _create_beside(path: Path, suffix: str) -> Path:
    """A new empty file in ``path``'s folder, created as ``open(path, "w")`` would create ``path``:
    mode 0666 less the umask (``tempfile.mkstemp`` would make it 0600, and the rename keeps that)."""
    for _ in range(_TEMP_NAME_TRIES):
        tmp = path.parent / f".{path.name}.{secrets.token_hex(4)}{suffix}"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        os.close(fd)
        return tmp
    raise FileExistsError(f"path: no free temporary name beside {path} after {_TEMP_NAME_TRIES} tries")


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    The temporary file lives in the destination folder so the final
    ``os.replace`` is a same-filesystem rename (atomic on POSIX and Windows).
    ``suffix`` defaults to the destination's suffix, for writers (numpy,
    OpenUSD) that pick the format from the file name. On any exception the
    temporary file is removed and ``path`` is left untouched.
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"path: {str(path)!r} is a directory, expected a file path")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _create_beside(path, path.suffix if suffix is None else suffix)
    try:
        if path.exists():  # overwriting keeps the file's mode, as writing into it would
            os.chmod(tmp, stat.S_IMODE(path.stat().st_mode))
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
