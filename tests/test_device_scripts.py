"""benchmarks/device_unpack.sh, the second call of a GPU machine's pair, on fake parts."""

import lzma
import shutil
import subprocess
import tarfile
from pathlib import Path

import pytest

UNPACK = Path(__file__).resolve().parents[1] / "benchmarks" / "device_unpack.sh"
pytestmark = pytest.mark.skipif(not (shutil.which("bash") and shutil.which("xz")), reason="needs bash and xz")


def _split(data: bytes, first: Path, second: Path) -> None:
    for path, part in ((first, data[: len(data) // 2]), (second, data[len(data) // 2:])):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(part)


def _unpack(root: Path, site: Path, parts: Path) -> subprocess.CompletedProcess:
    """Source the script in ``root`` with call 1's folders (/tmp/wp, /tmp/wc) moved under ``parts``."""
    script = UNPACK.read_text().replace("/tmp/wp/", f"{parts}/wp/").replace("/tmp/wc/", f"{parts}/wc/")
    (root / "unpack.sh").write_text(script)
    return subprocess.run(["bash", "-c", 'source unpack.sh || exit $?; echo "PYTHONPATH=$PYTHONPATH"'], cwd=root,
                          env={"SITE": str(site), "PATH": "/usr/bin:/bin"}, capture_output=True, text=True,
                          timeout=120)


def test_call_two_unpacks_warp_and_its_compiler_links_the_package_and_exports(tmp_path):
    root, parts, site = tmp_path / "tree", tmp_path / "parts", tmp_path / "site"
    (root / "warpgs").mkdir(parents=True)
    package = tmp_path / "package"
    (package / "warp" / "bin").mkdir(parents=True)
    (package / "warp" / "__init__.py").write_text("__version__ = 'fake'\n")
    with tarfile.open(tmp_path / "warp.tar", "w") as tar:
        tar.add(package / "warp", arcname="warp")
    _split(lzma.compress((tmp_path / "warp.tar").read_bytes()), parts / "wp" / "warp.part.aa",
           root / ".device" / "b" / "warp.part.ab")
    compiler = bytes(range(256)) * 100
    _split(lzma.compress(compiler), parts / "wc" / "clang.part.aa", root / ".device" / "c2" / "clang.part.ab")

    done = _unpack(root, site, parts)
    assert done.returncode == 0, done.stderr
    assert (site / "warp" / "__init__.py").read_text() == "__version__ = 'fake'\n"
    assert (site / "warp" / "bin" / "warp-clang.so").read_bytes() == compiler
    assert (root / "warpgs" / "kernels").readlink() == Path("../kernels")
    assert (root / "warpgs" / "assets").readlink() == Path("../assets")
    assert f"PYTHONPATH={site}:{root}" in done.stdout

    # A later call on the warm machine: call 1's parts are gone, the unpacked site is kept.
    shutil.rmtree(parts)
    again = _unpack(root, site, parts)
    assert again.returncode == 0 and f"PYTHONPATH={site}:{root}" in again.stdout, again.stderr


def test_a_machine_given_back_between_the_calls_stops_call_two(tmp_path):
    root = tmp_path / "tree"
    (root / "warpgs").mkdir(parents=True)
    done = _unpack(root, tmp_path / "site", tmp_path / "parts")
    assert done.returncode == 3 and "run call 1 again" in done.stderr
    assert "PYTHONPATH" not in done.stdout and not (root / "warpgs" / "kernels").exists()
