"""The client's cache of downloaded DAG files, keyed by server and id, checked by ETag."""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
from pathlib import Path


class DagCache:
    """Downloaded DAG files by ETag, one file per (server, id), written atomically.

    An entry is the ETag, a newline, then the ``.svdag`` bytes. Best effort: a cache
    that cannot be read or written is as good as an empty one.
    """

    def __init__(self, directory: Path) -> None:
        self.directory = directory

    def path(self, base_url: str, dag_id: str) -> Path:
        """The entry file of DAG ``dag_id`` of the server at ``base_url``."""
        key = hashlib.sha256(f"{base_url}\n{dag_id}".encode()).hexdigest()[:40]
        return self.directory / f"{key}.entry"

    def read(self, path: Path) -> tuple[str, bytes] | None:
        """``(etag, file bytes)`` of an entry, or None when there is no readable one."""
        try:
            raw = path.read_bytes()
        except OSError:
            return None
        etag, newline, data = raw.partition(b"\n")
        if not newline or not etag:
            return None
        return etag.decode("latin-1"), data

    def write(self, path: Path, etag: str, data: bytes) -> None:
        """Store an entry (through a temporary file renamed over it); errors are ignored."""
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
            try:
                with os.fdopen(fd, "wb") as f:
                    f.write(etag.encode("latin-1") + b"\n")
                    f.write(data)
                os.replace(tmp, path)
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
        except (OSError, UnicodeEncodeError):
            pass

    def drop(self, path: Path) -> None:
        """Remove an entry (a bad one); errors are ignored."""
        with contextlib.suppress(OSError):
            path.unlink(missing_ok=True)


def default_cache_dir() -> Path:
    """``platformdirs.user_cache_path("svdag") / "dags"``."""
    import platformdirs

    return platformdirs.user_cache_path("svdag") / "dags"
