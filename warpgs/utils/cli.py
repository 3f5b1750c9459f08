"""What every ``python -m warpgs.<command>`` shares: errors in one line, exit code 2, ``--debug``.

A user's mistake or the machine's state (a bad argument, a missing or odd file, a full disk, a
read-only folder, a port in use, a run folder another process holds) ends the command with one
line naming what and where; ``--debug`` shows the traceback instead. Anything else is a bug in
warpgs and keeps its traceback.
"""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Iterator

__all__ = ["add_debug_flag", "one_line_errors"]

# torch.save / torch.load report a failed write or an unreadable archive as a RuntimeError from its
# zip container (a full disk: "[enforce fail at inline_container.cc:...] . PytorchStreamWriter failed
# writing file ..."); these are the machine's state, not a bug.
_TORCH_IO_MARKERS = ("PytorchStreamWriter", "PytorchStreamReader", "inline_container")


def add_debug_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error instead of one line")


def _one_line(error: BaseException) -> str:
    text = " ".join(str(error).split()) or type(error).__name__
    if isinstance(error, OSError) and error.filename and str(error.filename) not in text:
        text += f": {error.filename}"
    return text


@contextlib.contextmanager
def one_line_errors(parser: argparse.ArgumentParser, debug: bool) -> Iterator[None]:
    """Run the ``with`` block; its expected errors exit 2 with ``prog: error: <one line>`` (``debug``: re-raised)."""
    try:
        yield
    except (ValueError, TypeError, OSError, RuntimeError) as e:
        if isinstance(e, RuntimeError) and not any(m in str(e) for m in _TORCH_IO_MARKERS):
            raise
        if debug:
            raise
        parser.exit(2, f"{parser.prog}: error: {_one_line(e)} (--debug shows the traceback)\n")
    except KeyboardInterrupt:
        if debug:
            raise
        parser.exit(130, f"{parser.prog}: interrupted\n")
