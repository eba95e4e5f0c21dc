"""Files written so that a reader sees the old bytes or the new, never a part.

Used by the store, the key file and ``svdag build``; no other module of the service
writes a file in place.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def fsync_dir(path: Path) -> None:
    """Make the entries of directory ``path`` (a rename into it) durable."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_synced(path: Path, data: bytes) -> None:
    """Write ``data`` to a new file ``path`` and fsync it (no rename)."""
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def write_atomic(path: Path, data: bytes, tmp_dir: Path | None = None, mode: int = 0o644) -> None:
    """Write ``data`` to ``path`` through a fsynced temporary file and a rename.

    Args:
        tmp_dir: where the temporary file goes, on ``path``'s file system (default:
            ``path``'s own directory, as a hidden file).
        mode: the permission bits of the new file (``0o600`` for secrets).
    """
    folder = path.parent if tmp_dir is None else tmp_dir
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.")
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
