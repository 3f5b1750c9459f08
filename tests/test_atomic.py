"""Atomic writes: all or nothing, with the mode a plain write would give the file."""

import contextlib
import os
import stat

import pytest
from conftest import random_gaussians

from warpgs.utils.atomic import atomic_write


@contextlib.contextmanager
def umask(mask: int):
    previous = os.umask(mask)
    try:
        yield
    finally:
        os.umask(previous)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.mark.skipif(os.name != "posix", reason="POSIX file modes")
@pytest.mark.parametrize("mask", [0o022, 0o002, 0o077])
def test_new_files_get_the_mode_a_plain_write_gives(tmp_path, mask):
    """0666 less the umask (not mkstemp's 0600, which the rename would keep), for every writer."""
    with umask(mask):
        (tmp_path / "plain").write_bytes(b"x")
        with atomic_write(tmp_path / "atomic.bin") as tmp:
            tmp.write_bytes(b"x")
        random_gaussians(4).save(tmp_path / "scene.npz")
    assert _mode(tmp_path / "plain") == 0o666 & ~mask
    assert _mode(tmp_path / "atomic.bin") == _mode(tmp_path / "scene.npz") == 0o666 & ~mask


@pytest.mark.skipif(os.name != "posix", reason="POSIX file modes")
def test_overwriting_keeps_the_file_mode(tmp_path):
    target = tmp_path / "kept.bin"
    target.write_bytes(b"old")
    os.chmod(target, 0o640)
    with umask(0o022), atomic_write(target) as tmp:
        tmp.write_bytes(b"new")
    assert target.read_bytes() == b"new" and _mode(target) == 0o640


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "f.bin"
    target.write_bytes(b"old")
    with pytest.raises(OSError, match="disk full"), atomic_write(target) as tmp:
        tmp.write_bytes(b"partial")
        raise OSError("disk full")
    assert target.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["f.bin"]
