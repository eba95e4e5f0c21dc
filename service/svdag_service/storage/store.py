"""The content-addressed DAG store on local disk, and the API's cache of open DAGs.

Layout under ``data/dags``: ``{id[:2]}/{id}/dag.svdag`` and ``.../stats.json`` (the
statistics, the ETag and the job's timestamps), the DAG's cached renders,
``.../renders/{key}.png``, and its cached exports, ``.../exports/{key}.{suffix}`` (each
written atomically; they count toward the quota and go with the DAG). An entry is
written as a temporary directory under ``data/tmp`` (each file fsynced) and renamed
into place, so it appears whole or not at all. A DAG's last use is its file's mtime
(the API touches it, at most every ``store_touch_seconds``); over the quota the least
recently used entries are removed. A DAG being served holds a shared ``flock`` on its
file, which the evictor's exclusive non-blocking lock respects; a DAG being built is not
in the store yet and the one just written is protected by the caller.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import mmap
import os
import shutil
import tempfile
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from svdag.format import decode
from svdag_service.fileio import fsync_dir, write_atomic, write_synced

DAG_FILE = "dag.svdag"
STATS_FILE = "stats.json"
RENDERS_DIR = "renders"
EXPORTS_DIR = "exports"
_DERIVED_DIRS = (RENDERS_DIR, EXPORTS_DIR)


def valid_id(dag_id: str) -> bool:
    """Whether ``dag_id`` looks like a build id (64 lowercase hex digits)."""
    return len(dag_id) == 64 and all(c in "0123456789abcdef" for c in dag_id)


@dataclass(frozen=True)
class StoredDag:
    """A DAG in the store.

    Attributes:
        id: build id.
        path: the ``.svdag`` file.
        size: its length in bytes.
        etag: strong ETag value, quoted: ``"<sha256 of the file>"``.
        meta: the ``stats.json`` object: ``stats``, ``etag``, ``size``, ``created_at``,
            ``started_at``, ``finished_at`` (epoch seconds).
    """

    id: str
    path: Path
    size: int
    etag: str
    meta: dict[str, Any]


def valid_render_key(key: str) -> bool:
    """Whether ``key`` can name a cached render (16 to 64 lowercase hex digits)."""
    return 16 <= len(key) <= 64 and all(c in "0123456789abcdef" for c in key)


class DagStore:
    """The DAGs on disk.

    Args:
        root: the ``dags`` directory.
        tmp_dir: scratch directory on the same file system.
        max_bytes: quota on the sum of ``.svdag`` sizes; 0 for none.
    """

    def __init__(self, root: Path, tmp_dir: Path, max_bytes: int = 0) -> None:
        self.root = root
        self.tmp_dir = tmp_dir
        self.max_bytes = max_bytes
        root.mkdir(parents=True, exist_ok=True)
        tmp_dir.mkdir(parents=True, exist_ok=True)

    def entry_dir(self, dag_id: str) -> Path:
        return self.root / dag_id[:2] / dag_id

    def dag_path(self, dag_id: str) -> Path:
        return self.entry_dir(dag_id) / DAG_FILE

    def render_path(self, dag_id: str, key: str) -> Path:
        """Where the render ``key`` (see :func:`valid_render_key`) of a DAG is cached."""
        if not valid_id(dag_id) or not valid_render_key(key):
            raise ValueError(f"bad DAG id or render key: {dag_id!r}, {key!r}")
        return self.entry_dir(dag_id) / RENDERS_DIR / f"{key}.png"

    def get_render(self, dag_id: str, key: str) -> bytes | None:
        """The cached render ``key`` of a stored DAG, or ``None``."""
        try:
            return self.render_path(dag_id, key).read_bytes()
        except FileNotFoundError:
            return None

    def put_render(self, dag_id: str, key: str, data: bytes, keep: int = 32) -> bool:
        """Cache a render of a stored DAG (atomically); ``False`` if the DAG is gone.

        The caller holds the DAG (a :meth:`DagCache.acquire`), so that it is not
        evicted meanwhile; the render then counts toward the quota with the DAG's file.
        At most ``keep`` renders of one DAG stay: the oldest go first.
        """
        path = self.render_path(dag_id, key)
        if not path.parent.parent.is_dir():
            return False
        try:
            path.parent.mkdir(exist_ok=True)
            write_atomic(path, data, self.tmp_dir)
        except FileNotFoundError:  # the entry was removed in between
            return False
        self._prune_renders(path.parent, keep)
        return True

    def _prune_renders(self, folder: Path, keep: int) -> None:
        aged: list[tuple[float, str]] = []
        with os.scandir(folder) as it:
            for item in it:
                with contextlib.suppress(FileNotFoundError):
                    aged.append((item.stat().st_mtime, item.path))
        for _, old in sorted(aged)[: max(0, len(aged) - keep)]:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(old)

    def export_path(self, dag_id: str, key: str, suffix: str) -> Path:
        """Where the export ``key`` (as :func:`valid_render_key`) of a DAG is cached;
        ``suffix``: its file name's ending (letters, digits, ``_`` and ``.``)."""
        ok_suffix = 0 < len(suffix) <= 40 and all(c.isalnum() or c in "_." for c in suffix)
        if not valid_id(dag_id) or not valid_render_key(key) or not ok_suffix:
            raise ValueError(f"bad DAG id, export key or suffix: {dag_id!r}, {key!r}, {suffix!r}")
        return self.entry_dir(dag_id) / EXPORTS_DIR / f"{key}.{suffix}"

    def put_export(
        self, dag_id: str, key: str, suffix: str, source: Path, keep: int = 8
    ) -> Path | None:
        """Move ``source`` (a whole file under :attr:`tmp_dir`) into the DAG's export cache;
        its path, or ``None`` if the DAG is gone (``source`` is then left to the caller).

        As :meth:`put_render`: the caller holds the DAG; at most ``keep`` exports of one
        DAG stay, the oldest go first.
        """
        path = self.export_path(dag_id, key, suffix)
        if not path.parent.parent.is_dir():
            return None
        try:
            path.parent.mkdir(exist_ok=True)
            os.rename(source, path)
            fsync_dir(path.parent)
        except FileNotFoundError:  # the entry was removed in between
            return None
        self._prune_renders(path.parent, keep)
        return path

    def renders(self, dag_id: str) -> list[str]:
        """The keys of a DAG's cached renders."""
        try:
            names = os.listdir(self.entry_dir(dag_id) / RENDERS_DIR)
        except (FileNotFoundError, NotADirectoryError):
            return []
        return sorted(n.removesuffix(".png") for n in names if n.endswith(".png"))

    def _renders_bytes(self, entry: str) -> int:
        """Bytes of an entry's cached renders and exports."""
        total = 0
        for name in _DERIVED_DIRS:
            try:
                it = os.scandir(os.path.join(entry, name))
            except (FileNotFoundError, NotADirectoryError):
                continue
            with it:
                for item in it:
                    with contextlib.suppress(FileNotFoundError):
                        total += item.stat().st_size
        return total

    def put(self, dag_id: str, data: bytes, meta: dict[str, Any]) -> StoredDag:
        """Check ``data`` (a whole ``.svdag`` file, crc included) and store it with ``meta``.

        Raises:
            svdag.FormatError: ``data`` is not a valid file (bad magic, header or crc).
        """
        decode(data)
        etag = '"' + hashlib.sha256(data).hexdigest() + '"'
        meta = {**meta, "etag": etag, "size": len(data)}
        final = self.entry_dir(dag_id)
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=self.tmp_dir, prefix="entry-"))
        try:
            write_synced(tmp / DAG_FILE, data)
            write_synced(tmp / STATS_FILE, json.dumps(meta, sort_keys=True).encode())
            fsync_dir(tmp)
            try:
                os.rename(tmp, final)
            except OSError as exc:
                if exc.errno not in (errno.ENOTEMPTY, errno.EEXIST):
                    raise
                shutil.rmtree(tmp, ignore_errors=True)  # the same content is already stored
            else:
                fsync_dir(final.parent)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        stored = self.get(dag_id)
        if stored is None:  # evicted in between by another process: store ours again
            raise FileNotFoundError(f"DAG {dag_id} vanished while being stored")
        return stored

    def get(self, dag_id: str) -> StoredDag | None:
        """The stored DAG, or ``None``."""
        if not valid_id(dag_id):
            return None
        entry = self.entry_dir(dag_id)
        try:
            meta = json.loads((entry / STATS_FILE).read_bytes())
            size = (entry / DAG_FILE).stat().st_size
        except FileNotFoundError:
            return None
        return StoredDag(dag_id, entry / DAG_FILE, size, str(meta["etag"]), meta)

    def has(self, dag_id: str) -> bool:
        return valid_id(dag_id) and self.dag_path(dag_id).is_file()

    def touch(self, dag_id: str) -> None:
        """Record a use of the DAG (its mtime) for the LRU order."""
        with contextlib.suppress(FileNotFoundError):
            os.utime(self.dag_path(dag_id))

    def entries(self) -> list[tuple[float, int, str]]:
        """``(last use, size, id)`` of every stored DAG; size: its file, renders and exports."""
        out: list[tuple[float, int, str]] = []
        for prefix in os.scandir(self.root):
            if not prefix.is_dir():
                continue
            for entry in os.scandir(prefix.path):
                try:
                    st = os.stat(os.path.join(entry.path, DAG_FILE))
                except FileNotFoundError:
                    continue
                size = st.st_size + self._renders_bytes(entry.path)
                out.append((st.st_mtime, size, entry.name))
        return out

    def total_bytes(self) -> int:
        return sum(size for _, size, _ in self.entries())

    def remove(self, dag_id: str) -> bool:
        """Remove a DAG unless it is being served; whether it was removed."""
        path = self.dag_path(dag_id)
        try:
            fd = os.open(path, os.O_RDONLY)
        except FileNotFoundError:
            return False
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return False
            trash = Path(tempfile.mkdtemp(dir=self.tmp_dir, prefix="evict-"))
            try:
                os.rename(self.entry_dir(dag_id), trash / dag_id)
            except FileNotFoundError:
                return False
            finally:
                shutil.rmtree(trash, ignore_errors=True)
            return True
        finally:
            os.close(fd)

    def enforce_quota(
        self, protect: Iterable[str] = (), on_evict: Callable[[str], None] | None = None
    ) -> list[str]:
        """Remove least recently used DAGs until the quota holds; returns the removed ids.

        DAGs in ``protect`` and DAGs being served are skipped.
        """
        if self.max_bytes <= 0:
            return []
        entries = self.entries()
        total = sum(size for _, size, _ in entries)
        keep = set(protect)
        removed: list[str] = []
        for _, size, dag_id in sorted(entries):
            if total <= self.max_bytes:
                break
            if dag_id in keep or not self.remove(dag_id):
                continue
            total -= size
            removed.append(dag_id)
            if on_evict is not None:
                on_evict(dag_id)
        return removed


class OpenDag:
    """A stored DAG mapped into memory, shared by the requests that serve it.

    While :attr:`users` > 0 the file holds a shared ``flock`` so that no process
    evicts it. ``view`` is a read-only memoryview of the whole file.
    """

    def __init__(self, stored: StoredDag, fd: int, ino: int, mm: mmap.mmap) -> None:
        self.stored = stored
        self.fd = fd
        self.ino = ino
        self.mm = mm
        self.view = memoryview(mm)
        self.users = 0
        self.touched = 0.0

    def close(self) -> None:
        # A response may still hold a slice; the map then goes with its last reference.
        with contextlib.suppress(BufferError):
            self.view.release()
            self.mm.close()
        os.close(self.fd)


class DagCache:
    """The API process's cache of open, mapped DAGs: hot DAGs cost no disk or database read.

    Used from the event loop thread only. Each :meth:`acquire` checks with one
    ``stat`` that the file is still the one mapped (another process may have evicted it).

    Args:
        store: the DAG store.
        max_entries: DAGs kept open; the least recently used unused one is closed first.
        touch_seconds: a DAG's use is recorded on disk at most this often.
        on_lookup: called with ``True`` for each :meth:`acquire` served from the cache,
            ``False`` for each that had to open the file (metrics).
    """

    def __init__(
        self,
        store: DagStore,
        max_entries: int,
        touch_seconds: float,
        on_lookup: Callable[[bool], None] | None = None,
    ) -> None:
        self.store = store
        self._on_lookup = on_lookup
        self.max_entries = max_entries
        self.touch_seconds = touch_seconds
        self._open: OrderedDict[str, OpenDag] = OrderedDict()

    def _current(self, dag_id: str) -> OpenDag | None:
        dag = self._open.get(dag_id)
        if dag is None:
            return None
        try:
            same = os.stat(dag.stored.path).st_ino == dag.ino
        except FileNotFoundError:
            same = False
        if not same:
            self._drop(dag_id)
            return None
        self._open.move_to_end(dag_id)
        return dag

    def _drop(self, dag_id: str) -> None:
        dag = self._open.pop(dag_id, None)
        if dag is not None and dag.users == 0:
            dag.close()

    def _load(self, dag_id: str) -> OpenDag | None:
        stored = self.store.get(dag_id)
        if stored is None:
            return None
        try:
            fd = os.open(stored.path, os.O_RDONLY)
        except FileNotFoundError:
            return None
        try:
            st = os.fstat(fd)
            mm = mmap.mmap(fd, st.st_size, prot=mmap.PROT_READ)
        except BaseException:
            os.close(fd)
            raise
        dag = OpenDag(stored, fd, st.st_ino, mm)
        self._open[dag_id] = dag
        while len(self._open) > self.max_entries:
            victim = next((k for k, v in self._open.items() if v.users == 0), None)
            if victim is None or victim == dag_id:
                break
            self._drop(victim)
        return dag

    def peek(self, dag_id: str) -> StoredDag | None:
        """The stored DAG's metadata (from the cache when open)."""
        dag = self._current(dag_id)
        if dag is not None:
            return dag.stored
        return self.store.get(dag_id)

    def acquire(self, dag_id: str) -> OpenDag | None:
        """The open DAG, pinned against eviction until :meth:`release`; ``None`` if not stored."""
        dag = self._current(dag_id)
        if dag is None:
            if self._on_lookup is not None:
                self._on_lookup(False)
            dag = self._load(dag_id)
            if dag is None:
                return None
        elif self._on_lookup is not None:
            self._on_lookup(True)
        if dag.users == 0:
            try:
                fcntl.flock(dag.fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:  # being evicted right now
                self._drop(dag_id)
                return None
            try:
                if os.stat(dag.stored.path).st_ino != dag.ino:
                    raise FileNotFoundError
            except FileNotFoundError:
                fcntl.flock(dag.fd, fcntl.LOCK_UN)
                self._drop(dag_id)
                return None
        dag.users += 1
        now = time.monotonic()
        if now - dag.touched >= self.touch_seconds or dag.touched == 0.0:
            dag.touched = now
            self.store.touch(dag_id)
        return dag

    def release(self, dag: OpenDag) -> None:
        """End one use of ``dag``."""
        dag.users -= 1
        if dag.users == 0:
            if self._open.get(dag.stored.id) is dag:
                fcntl.flock(dag.fd, fcntl.LOCK_UN)
            else:
                dag.close()

    def forget(self, dag_id: str) -> None:
        """Close the DAG's mapping unless it is in use (it was removed: free its space)."""
        self._drop(dag_id)

    def close(self) -> None:
        for dag_id in list(self._open):
            self._drop(dag_id)
