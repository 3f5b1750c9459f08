"""A run's metrics.jsonl: one JSON record a line, appended while the run trains."""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["read_records"]


def read_records(path: str | Path) -> list[dict]:
    """The records of ``path``, in order. A last line cut short (the writer killed while appending it) is
    dropped; a bad line before it is a ValueError naming the file and the line."""
    path = Path(path)
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    records = []
    for k, line in enumerate(lines):
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as e:
            if k < len(lines) - 1:
                raise ValueError(f"line {k + 1} of {path} is not JSON ({e}); only a last line cut short is "
                                 f"dropped") from None
    return records
