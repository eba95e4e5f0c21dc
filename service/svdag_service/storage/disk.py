"""The data directory's disk: free space, what an ``OSError`` of a write means, and
sweeping what crashed processes left in its scratch folder."""

from __future__ import annotations

import errno
import logging
import os
import shutil
import time
from pathlib import Path

log = logging.getLogger("svdag.storage")

FULL = frozenset({errno.ENOSPC, errno.EDQUOT})
READ_ONLY = frozenset({errno.EROFS, errno.EACCES, errno.EPERM})


def free_bytes(path: Path) -> int:
    """Bytes an unprivileged writer may still use on ``path``'s file system."""
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize


def is_full(exc: OSError) -> bool:
    """The write failed for want of space (or of quota)."""
    return exc.errno in FULL


def is_read_only(exc: OSError) -> bool:
    """The write failed because the data directory may not be written."""
    return exc.errno in READ_ONLY


def stale_scratch_seconds(body_max_seconds: float) -> float:
    """How long a scratch entry must lie untouched before a sweep takes it: an hour, or
    twice the longest an upload may take (it is written to all along)."""
    return max(3600.0, 2 * body_max_seconds)


def sweep(tmp_dir: Path, older_than_seconds: float) -> int:
    """Remove what lies in ``tmp_dir`` untouched for ``older_than_seconds`` (uploads and
    entries of processes that died); returns how many entries went. Younger ones may
    belong to a live process sharing the directory, and stay."""
    cutoff = time.time() - older_than_seconds
    removed = 0
    try:
        entries = list(os.scandir(tmp_dir))
    except FileNotFoundError:
        return 0
    for entry in entries:
        try:
            if entry.stat(follow_symlinks=False).st_mtime >= cutoff:
                continue
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(entry.path)
            else:
                os.unlink(entry.path)
            removed += 1
        except FileNotFoundError:
            continue
        except OSError as exc:
            log.warning("cannot sweep a scratch entry: %s", exc.strerror)
    if removed:
        log.info("swept %d stale entries from the scratch directory", removed)
    return removed
