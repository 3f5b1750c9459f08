"""One owner per folder: an OS file lock held for a run's (or a build's) life.

The lock is ``fcntl.flock`` (POSIX) on ``<folder>/.lock``. The OS drops it
when the process exits however it exits (a crash, SIGKILL), so a lock is never stale; the file
itself stays and names the last holder's PID, which only the refusal message reads.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from pathlib import Path

__all__ = ["LOCK_NAME", "FolderInUse", "hold_folder"]

LOCK_NAME = ".lock"


class FolderInUse(ValueError):
    """Another process holds the folder's lock (a ValueError, so every command reports it in one line)."""


def _lock(fd: int, wait: bool) -> bool:
    import fcntl

    try:
        fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
    except BlockingIOError:
        return False
    return True


def _holder(fd: int) -> str:
    return os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"


@contextlib.contextmanager
def hold_folder(folder: str | os.PathLike, what: str, wait: bool = False) -> Iterator[Path]:
    """Hold ``folder`` (created if missing) exclusively for the ``with`` block.

    ``what`` names the folder in the refusal: "--run", "data root". A second holder, in this
    process or another, gets :class:`FolderInUse` naming the holder's PID, or with ``wait`` waits
    for it (saying so once on stderr). A folder this call created and left holding nothing but the
    lock file is removed again on the way out, so a refused configuration leaves no empty run
    folder behind.
    """
    folder = Path(folder)
    created = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        if not _lock(fd, wait=False):
            if not wait:
                raise FolderInUse(f"{what}: {folder} is in use by process {_holder(fd)} (one process at a time: "
                                  f"wait for it to end or pick another folder)")
            print(f"{what}: {folder} is in use by process {_holder(fd)}; waiting for it", file=sys.stderr, flush=True)
            _lock(fd, wait=True)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        try:
            yield folder
        finally:
            if created and [p.name for p in folder.iterdir()] == [LOCK_NAME]:
                with contextlib.suppress(OSError):  # another process took the folder meanwhile: keep it
                    path.unlink()
                    folder.rmdir()
    finally:
        os.close(fd)
