"""benchmarks/device_unpack.sh, the second call of a GPU machine's pair, on fake parts."""

import lzma
import os
import shutil
import subprocess
import tarfile
import zipfile
from pathlib import Path

import pytest

UNPACK = Path(__file__).resolve().parents[1] / "benchmarks" / "device_unpack.sh"
pytestmark = pytest.mark.skipif(not (shutil.which("bash") and shutil.which("xz")), reason="needs bash and xz")
COMPILER = bytes(range(256)) * 100


def _split(data: bytes, first: Path, second: Path) -> None:
    for path, part in ((first, data[: len(data) // 2]), (second, data[len(data) // 2:])):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(part)


def _wheel(folder: Path) -> None:
    """A wheel of one module, ``fakedep``, as pip installs it."""
    folder.mkdir(parents=True)
    info = "fakedep-0.1.dist-info"
    with zipfile.ZipFile(folder / "fakedep-0.1-py3-none-any.whl", "w") as whl:
        whl.writestr("fakedep/__init__.py", "")
        whl.writestr(f"{info}/METADATA", "Metadata-Version: 2.1\nName: fakedep\nVersion: 0.1\n")
        whl.writestr(f"{info}/WHEEL", "Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\nTag: py3-none-any\n")
        whl.writestr(f"{info}/RECORD", "")


def _parts(tmp_path: Path, root: Path, parts: Path) -> None:
    """Call 1's folders under ``parts`` and call 2's carried ones under ``root``, of a fake warp package."""
    package = tmp_path / "package"
    (package / "warp" / "bin").mkdir(parents=True)
    (package / "warp" / "__init__.py").write_text("__version__ = 'fake'\n")
    with tarfile.open(tmp_path / "warp.tar", "w") as tar:
        tar.add(package / "warp", arcname="warp")
    _split(lzma.compress((tmp_path / "warp.tar").read_bytes()), parts / "wp" / "warp.part.aa",
           root / ".device" / "b" / "warp.part.ab")
    _split(lzma.compress(COMPILER), parts / "wc" / "clang.part.aa", root / ".device" / "c2" / "clang.part.ab")
    _wheel(root / ".device" / "deps")


def _unpack(root: Path, site: Path, parts: Path) -> subprocess.CompletedProcess:
    """Source the script in ``root`` with call 1's folders (/tmp/wp, /tmp/wc) moved under ``parts``."""
    script = UNPACK.read_text().replace("/tmp/wp/", f"{parts}/wp/").replace("/tmp/wc/", f"{parts}/wc/")
    (root / "unpack.sh").write_text(script)
    env = {"SITE": str(site), "PATH": os.environ["PATH"], "HOME": os.environ.get("HOME", str(root))}
    return subprocess.run(["bash", "-c", 'source unpack.sh || exit $?; echo "PYTHONPATH=$PYTHONPATH"'], cwd=root,
                          env=env, capture_output=True, text=True, timeout=300)


def _tree(tmp_path: Path) -> Path:
    root = tmp_path / "tree"
    (root / "warpgs").mkdir(parents=True)
    return root


def test_call_two_unpacks_warp_its_compiler_and_the_wheels_links_the_package_and_exports(tmp_path):
    root, parts, site = _tree(tmp_path), tmp_path / "parts", tmp_path / "site"
    _parts(tmp_path, root, parts)
    done = _unpack(root, site, parts)
    assert done.returncode == 0, done.stderr
    assert "device_unpack: warp fake in" in done.stdout  # imported from the site, not this machine's warp
    assert (site / "warp" / "bin" / "warp-clang.so").read_bytes() == COMPILER
    assert (site / "fakedep" / "__init__.py").is_file()
    assert (root / "warpgs" / "kernels").readlink() == Path("../kernels")
    assert (root / "warpgs" / "assets").readlink() == Path("../assets")
    assert f"PYTHONPATH={site}:{root}\n" in done.stdout

    # A later call on the warm machine: call 1's parts are gone, the unpacked site is kept.
    shutil.rmtree(parts)
    again = _unpack(root, site, parts)
    assert again.returncode == 0 and "warp fake" in again.stdout, again.stderr


def test_a_machine_given_back_between_the_calls_stops_call_two(tmp_path):
    root = _tree(tmp_path)
    done = _unpack(root, tmp_path / "site", tmp_path / "parts")
    assert done.returncode == 3 and "run call 1 again" in done.stderr
    assert "PYTHONPATH" not in done.stdout and not (root / "warpgs" / "kernels").exists()


def test_a_cut_part_leaves_no_site_that_a_later_call_would_trust(tmp_path):
    root, parts, site = _tree(tmp_path), tmp_path / "parts", tmp_path / "site"
    _parts(tmp_path, root, parts)
    second = root / ".device" / "b" / "warp.part.ab"
    second.write_bytes(second.read_bytes()[:-40])
    done = _unpack(root, site, parts)
    assert done.returncode == 3 and "unpacking into" in done.stderr, done.stderr
    assert not (site / ".unpacked").exists()
    assert _unpack(root, site, parts).returncode == 3  # tried again, not taken as unpacked
