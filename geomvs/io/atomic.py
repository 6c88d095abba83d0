"""Atomic file writes: a reader never sees a half-written file (a public contract: models and tools use it).

The content goes to a temporary file in the destination's folder (same file system, so the
final ``os.replace`` is a single atomic rename), is flushed to disk, and only then replaces the
destination. If anything fails on the way the temporary file is removed and the destination is
left as it was.
"""

from __future__ import annotations

import errno
import os
import re
import secrets
from pathlib import Path

__all__ = ["atomic_write_bytes", "remove_stale_temporaries"]

# The temporary name atomic_write_bytes gives ``name``: ``.{name}.{12 hex digits}.tmp``.
_TEMPORARY = re.compile(r"^\..+\.[0-9a-f]{12}\.tmp$")


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically.

    Args:
        path: destination file; its folder must exist.
        data: the complete file content.

    Raises:
        FileNotFoundError: if the destination's folder does not exist.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise FileNotFoundError(errno.ENOENT, "folder to write into does not exist", path)
    base = os.path.basename(path)
    while True:
        tmp = os.path.join(folder, f".{base}.{secrets.token_hex(6)}.tmp")
        try:
            # Creating with 0o666 lets the process umask decide the final permissions, as a
            # plain open() would; tempfile.mkstemp would leave the file readable by us only.
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
            break
        except FileExistsError:
            continue
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def remove_stale_temporaries(folder: str | os.PathLike) -> list[Path]:
    """Remove the temporary files that interrupted :func:`atomic_write_bytes` calls left in ``folder``.

    A write killed between creating its temporary file and the rename (``kill -9``, a power cut) leaves
    ``.{name}.{hex}.tmp`` behind; only files of exactly that pattern are removed. Call it when no other
    process is writing into ``folder``.

    Args:
        folder: the folder (a missing one has none).

    Returns:
        The files removed.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return []
    stale = [path for path in sorted(folder.iterdir()) if path.is_file() and _TEMPORARY.match(path.name)]
    for path in stale:
        path.unlink(missing_ok=True)
    return stale
