"""Atomic file writes: a file is either its old version or the complete new one.

Every writer in warpgs goes through :func:`atomic_write`, so an interrupted run
(Ctrl-C, out of disk, a killed job) never leaves a truncated checkpoint, scene
or export behind.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator

__all__ = ["atomic_write"]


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
    fd, tmp_name = tempfile.mkstemp(
        dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix if suffix is None else suffix
    )
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
