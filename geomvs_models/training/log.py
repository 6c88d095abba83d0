"""The training logs: one JSON object per line (``log.jsonl`` per step, ``val.jsonl`` per validation)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from geomvs.io.atomic import atomic_write_bytes

__all__ = ["append_log", "read_log", "truncate_log"]


def append_log(path: str | os.PathLike, entry: dict) -> None:
    """Append ``entry`` to the log ``path`` as one JSON line (the file is made if missing).

    Args:
        path: the log file.
        entry: JSON-serialisable values.
    """
    with open(path, "a") as file:
        file.write(json.dumps(entry) + "\n")


def read_log(path: str | os.PathLike) -> list[dict]:
    """The entries of the log ``path``, in order (none if the file does not exist; blank lines are skipped).

    Args:
        path: the log file.

    Returns:
        One dict per line.

    Raises:
        ValueError: a line that is not JSON, naming the file and line.
    """
    path = Path(path)
    if not path.is_file():
        return []
    entries = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if line.strip():
            try:
                entries.append(json.loads(line))
            except json.JSONDecodeError as error:
                raise ValueError(f"{path}:{number}: expected one JSON object per line ({error})") from None
    return entries


def truncate_log(path: str | os.PathLike, steps: int) -> None:
    """Drop the entries of steps after ``steps``, atomically (a crash may have logged steps it never saved).

    Args:
        path: the log file (made empty if missing).
        steps: the last step kept.

    Raises:
        ValueError: a line that is not JSON.
    """
    entries = [entry for entry in read_log(path) if entry["step"] <= steps]
    atomic_write_bytes(path, "".join(json.dumps(entry) + "\n" for entry in entries).encode())
