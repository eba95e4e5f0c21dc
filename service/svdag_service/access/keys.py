"""API keys: the key file, its entries, and looking a presented key up.

The file (``SVDAG_KEYS_FILE``, default ``SVDAG_DATA/keys.json``, mode 0600 when
``svdag keys`` creates it, kept as it is when it rewrites it) holds, per
key, its name, the sha256 of the key, its scopes and limits; never the key itself,
which ``svdag keys add`` prints once. A key is ``svdag_`` and 43 URL-safe characters
(256 random bits), so one unsalted sha256 is enough to keep it secret at rest.

The API reads the file again whenever it changes on disk, so a key added or revoked
by ``svdag keys`` takes effect at the next request, in every API process.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import secrets
import stat
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

from svdag_service.fileio import write_atomic

KEY_PREFIX = "svdag_"
FILE_VERSION = 1
NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-_.")
MAX_NAME = 64


class Scope(StrEnum):
    """What a key may do: ``read`` (GET, rays, renders), ``build`` (POST /build, cancel
    and delete its own), ``admin`` (everything, everyone's jobs and DAGs)."""

    READ = "read"
    BUILD = "build"
    ADMIN = "admin"


class KeyFileError(ValueError):
    """The key file or a request to change it is unusable (the message says why)."""


@dataclass(frozen=True)
class ApiKey:
    """One key's record.

    Attributes:
        name: unique, 1-64 of ``[A-Za-z0-9._-]``; jobs and DAGs record it as their owner.
        sha256: hex digest of the key.
        scopes: what it may do.
        max_depth: deepest build it may ask for (``None``: ``SVDAG_MAX_DEPTH``).
        max_jobs: its jobs queued or running at once (``None``: no limit).
        max_stored_bytes: bytes of stored DAGs it may own (``None``: no limit).
        created_at: Unix time.
    """

    name: str
    sha256: str
    scopes: frozenset[Scope]
    max_depth: int | None = None
    max_jobs: int | None = None
    max_stored_bytes: int | None = None
    created_at: float = field(default_factory=time.time)

    def allows(self, scope: Scope) -> bool:
        return Scope.ADMIN in self.scopes or scope in self.scopes

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        out["scopes"] = sorted(s.value for s in self.scopes)
        return out

    @classmethod
    def from_json(cls, obj: Any) -> ApiKey:
        if not isinstance(obj, dict):
            raise KeyFileError("a key entry is not an object")
        try:
            key = cls(
                name=str(obj["name"]),
                sha256=str(obj["sha256"]),
                scopes=parse_scopes(obj["scopes"]),
                max_depth=_optional_int(obj.get("max_depth")),
                max_jobs=_optional_int(obj.get("max_jobs")),
                max_stored_bytes=_optional_int(obj.get("max_stored_bytes")),
                created_at=float(obj.get("created_at") or 0.0),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise KeyFileError(f"a key entry is malformed: {exc}") from None
        check_name(key.name)
        return key


def _optional_int(value: Any) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"limit {value!r} is not a non-negative integer")
    return value


def parse_scopes(value: str | Sequence[str]) -> frozenset[Scope]:
    """``"read,build"`` or ``["read", "build"]`` as scopes; unknown names are an error."""
    names = value.split(",") if isinstance(value, str) else list(value)
    scopes = set()
    for name in (n.strip() for n in names):
        try:
            scopes.add(Scope(name))
        except ValueError:
            known = ", ".join(s.value for s in Scope)
            raise KeyFileError(f"unknown scope {name[:40]!r}; scopes are {known}") from None
    if not scopes:
        raise KeyFileError("a key needs at least one scope")
    return frozenset(scopes)


def check_name(name: str) -> None:
    if not 1 <= len(name) <= MAX_NAME or not set(name) <= NAME_CHARS:
        raise KeyFileError(
            f"key names are 1-{MAX_NAME} characters of letters, digits, '-', '_' and '.'"
        )


def new_key() -> str:
    """A fresh random key (256 bits)."""
    return KEY_PREFIX + secrets.token_urlsafe(32)


def key_hash(key: str) -> str:
    return hashlib.sha256(key.encode("utf-8", "surrogateescape")).hexdigest()


class KeyFile:
    """The key file at ``path``: read (cached until it changes) and changed under a lock."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._stamp: tuple[int, int, int] | None = None
        self._by_hash: dict[str, ApiKey] = {}

    def exists(self) -> bool:
        return self.path.is_file()

    def keys(self) -> list[ApiKey]:
        """Every key, by name."""
        return sorted(self._current().values(), key=lambda k: k.name)

    def configured(self) -> bool:
        """Whether the service needs keys: the file exists and holds at least one key."""
        return bool(self._current())

    def lookup(self, presented: str) -> ApiKey | None:
        """The key whose hash matches ``presented``, if any."""
        if not presented.startswith(KEY_PREFIX) or len(presented) > 128:
            return None
        return self._current().get(key_hash(presented))

    def _current(self) -> dict[str, ApiKey]:
        try:
            st = self.path.stat()
        except FileNotFoundError:
            self._stamp, self._by_hash = None, {}
            return self._by_hash
        stamp = (st.st_ino, st.st_size, st.st_mtime_ns)
        if stamp != self._stamp:
            self._by_hash = {k.sha256: k for k in _read(self.path)}
            self._stamp = stamp
        return self._by_hash

    def add(self, key: ApiKey) -> None:
        """Record ``key``; its name must be new."""
        with self._locked() as keys:
            if any(k.name == key.name for k in keys):
                raise KeyFileError(f"a key named {key.name!r} exists; revoke it first")
            keys.append(key)

    def revoke(self, name: str) -> bool:
        """Remove the key named ``name``; ``False`` when there is none."""
        with self._locked() as keys:
            before = len(keys)
            keys[:] = [k for k in keys if k.name != name]
            return len(keys) != before

    @contextlib.contextmanager
    def _locked(self) -> Iterator[list[ApiKey]]:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        lock = self.path.with_name(self.path.name + ".lock")
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            keys = _read(self.path) if self.path.exists() else []
            # A new file is 0600; a rewrite keeps the file's mode (a container's user may
            # have been given read access to it: docker/compose.yaml).
            mode = stat.S_IMODE(self.path.stat().st_mode) if self.path.exists() else 0o600
            yield keys
            body = {"version": FILE_VERSION, "keys": [k.to_json() for k in keys]}
            write_atomic(self.path, (json.dumps(body, indent=2) + "\n").encode(), mode=mode)
        finally:
            os.close(fd)


def _read(path: Path) -> list[ApiKey]:
    try:
        body = json.loads(path.read_bytes())
    except (OSError, ValueError) as exc:
        raise KeyFileError(f"the key file {path} cannot be read: {exc}") from None
    if not isinstance(body, dict) or body.get("version") != FILE_VERSION:
        raise KeyFileError(f"the key file {path} is not a version-{FILE_VERSION} key file")
    entries = body.get("keys")
    if not isinstance(entries, list):
        raise KeyFileError(f"the key file {path} has no list of keys")
    return [ApiKey.from_json(e) for e in entries]
