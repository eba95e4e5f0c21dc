"""An OBJ with its MTL and texture images, uploaded as one ``.zip``, read in memory.

Nothing but the given bytes is read: entries are decompressed into memory with bounded
reads (limits on entries, total uncompressed bytes and compression ratio, so a zip bomb
stops at the limit, not at the end of memory), names are normalized and resolved only
inside the archive, and :meth:`Archive.resolver` gives trimesh the archive's files and
nothing else. A texture or MTL the model refers to but the archive lacks is a warning
(:attr:`Archive.warnings`), not an error: the mesh still voxelizes.

May import: :mod:`svdag_service.settings`, :mod:`svdag_service.builder.mesh_errors`.
"""

from __future__ import annotations

import io
import stat
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import PurePosixPath
from typing import Any

from svdag_service.builder.mesh_errors import MeshError, MeshTooLarge
from svdag_service.settings import Settings

__all__ = [
    "Archive",
    "ArchiveLimits",
    "ArchiveResolver",
    "entry_names",
    "read_archive",
    "read_files",
]

_CHUNK = 1 << 16
_MIB = 1 << 20


@dataclass(frozen=True)
class ArchiveLimits:
    """What a ``.zip`` upload may hold.

    Attributes:
        max_entries: entries (files and folders) in the archive.
        max_total_bytes: uncompressed bytes of all files together (``Settings.max_archive_bytes``).
        max_ratio: uncompressed over compressed size, of each entry and of the whole archive.
        ratio_min_bytes: entries (and archives) smaller than this, uncompressed, are never
            refused for their ratio (small text files compress well).
    """

    max_entries: int = 1000
    max_total_bytes: int = Settings.model_fields["max_archive_bytes"].default
    max_ratio: float = 100.0
    ratio_min_bytes: int = _MIB

    @classmethod
    def from_settings(cls, settings: Settings) -> ArchiveLimits:
        return cls(max_total_bytes=settings.max_archive_bytes)


class ArchiveResolver:
    """A trimesh resolver serving the files of an archive, relative to the OBJ's folder;
    names that are not in the archive (or leave it) raise ``FileNotFoundError``."""

    def __init__(self, files: dict[str, bytes], folder: str) -> None:
        self._files = files
        self._folder = folder

    def lookup(self, name: str) -> str | None:
        """The archive name ``name`` (as an OBJ or MTL writes it) refers to, or ``None``.

        A name with MTL options before it (``-s 1 1 1 wood.png``) is also tried by its
        last word.
        """
        for candidate in (name.strip(), *name.split()[-1:]):
            resolved = _resolve(self._folder, candidate)
            if resolved is not None and resolved in self._files:
                return resolved
        return None

    def get(self, name: str) -> bytes:
        resolved = self.lookup(name)
        if resolved is None:
            raise FileNotFoundError(f"{name!r} is not in the archive")
        return self._files[resolved]

    def namespaced(self, namespace: str) -> ArchiveResolver:
        resolved = _resolve(self._folder, namespace)
        if resolved is None:
            raise FileNotFoundError(f"{namespace!r} leaves the archive")
        return ArchiveResolver(self._files, resolved)

    def write(self, name: str, data: Any) -> None:
        raise MeshError("writing files is not allowed")

    def keys(self) -> list[str]:
        return sorted(self._files)

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and self.lookup(name) is not None

    def __getitem__(self, name: str) -> bytes:
        return self.get(name)


@dataclass(frozen=True)
class Archive:
    """The files of a ``.zip`` upload.

    Attributes:
        obj_name: the archive name of the OBJ to build.
        files: every file, by normalized name (``folder/name.ext``), with its bytes.
        warnings: what the OBJ or its MTL refer to but the archive lacks, in words.
    """

    obj_name: str
    files: dict[str, bytes]
    warnings: list[str] = field(default_factory=list)

    @property
    def obj(self) -> bytes:
        return self.files[self.obj_name]

    def resolver(self) -> ArchiveResolver:
        """A resolver for ``trimesh.load(..., resolver=...)`` of :attr:`obj`."""
        return ArchiveResolver(self.files, str(PurePosixPath(self.obj_name).parent))


def read_archive(
    data: bytes, limits: ArchiveLimits | None = None, obj_name: str | None = None
) -> Archive:
    """Read a ``.zip`` of one OBJ, its MTL files and texture images.

    Args:
        data: the archive's bytes.
        limits: what the archive may hold; by default :class:`ArchiveLimits`'s.
        obj_name: the OBJ to build when the archive holds several.

    Raises:
        MeshTooLarge: too many entries, too many bytes, or too high a compression ratio.
        MeshError: not a zip, an unsafe or duplicate entry name, a symlink or encrypted
            entry, a corrupt entry, or no (or more than one) ``.obj`` file.
    """
    files = read_files(data, limits)
    chosen = _choose_obj(files, obj_name)
    result = Archive(chosen, files)
    result.warnings.extend(_missing_references(result))
    return result


def read_files(data: bytes, limits: ArchiveLimits | None = None) -> dict[str, bytes]:
    """Every file of a ``.zip`` by normalized name, read within ``limits`` (by default
    :class:`ArchiveLimits`'s); raises as :func:`read_archive` does, but for the OBJ."""
    limits = limits or ArchiveLimits()
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, ValueError) as exc:
        raise MeshError(f"the upload is not a readable zip archive ({exc})") from None
    with archive:
        entries = _checked_entries(archive, len(data), limits)
        return _read_entries(archive, entries, len(data), limits)


def entry_names(archive: zipfile.ZipFile, limits: ArchiveLimits | None = None) -> list[str]:
    """The normalized names of an archive's files (its entries counted against ``limits``
    first; nothing is decompressed)."""
    limits = limits or ArchiveLimits()
    infos = archive.infolist()
    if len(infos) > limits.max_entries:
        raise MeshTooLarge(
            f"the archive holds {len(infos)} entries; at most {limits.max_entries} are accepted"
        )
    return [name for info in infos if (name := _entry_name(info)) is not None]


def _checked_entries(
    archive: zipfile.ZipFile, size: int, limits: ArchiveLimits
) -> dict[str, zipfile.ZipInfo]:
    """The file entries by normalized name, checked on their declared sizes before any
    byte of them is decompressed."""
    infos = archive.infolist()
    if len(infos) > limits.max_entries:
        raise MeshTooLarge(
            f"the archive holds {len(infos)} entries; at most {limits.max_entries} are accepted"
        )
    entries: dict[str, zipfile.ZipInfo] = {}
    for info in infos:
        name = _entry_name(info)
        if name is None:
            continue
        if name in entries:
            raise MeshError(f"the archive holds {name!r} twice ({info.filename!r})")
        _check_ratio(name, info.file_size, info.compress_size, limits)
        entries[name] = info
    total = sum(info.file_size for info in entries.values())
    _check_total(total, size, limits)
    return entries


def _entry_name(info: zipfile.ZipInfo) -> str | None:
    """The normalized name of a file entry; ``None`` for a folder."""
    raw = info.orig_filename  # zipfile cuts ``filename`` at a NUL
    if "\0" in raw:
        raise MeshError(f"the archive has an entry name with a NUL character ({raw!r})")
    if stat.S_ISLNK(info.external_attr >> 16):
        raise MeshError(f"the archive entry {raw!r} is a symbolic link; links are not accepted")
    if info.flag_bits & 0x1:
        raise MeshError(f"the archive entry {raw!r} is encrypted")
    text = raw.replace("\\", "/")
    if text.startswith("/") or (len(text) > 1 and text[1] == ":"):
        raise MeshError(f"the archive entry {raw!r} has an absolute path")
    parts = [p for p in text.split("/") if p not in ("", ".")]
    if ".." in parts:
        raise MeshError(f"the archive entry {raw!r} has a '..' in its path")
    if info.is_dir() or text.endswith("/") or not parts:
        return None
    return "/".join(parts)


def _resolve(folder: str, name: str) -> str | None:
    """``name`` relative to the archive folder ``folder``, normalized; ``None`` if it is
    empty, absolute, holds a NUL or leaves the archive."""
    text = name.replace("\\", "/")
    if not text or "\0" in text or text.startswith("/") or (len(text) > 1 and text[1] == ":"):
        return None
    parts: list[str] = [p for p in folder.split("/") if p not in ("", ".")]
    for part in text.split("/"):
        if part == "..":
            if not parts:
                return None
            parts.pop()
        elif part not in ("", "."):
            parts.append(part)
    return "/".join(parts) if parts else None


def _check_ratio(name: str, expanded: int, compressed: int, limits: ArchiveLimits) -> None:
    if expanded >= limits.ratio_min_bytes and expanded > limits.max_ratio * max(compressed, 1):
        raise MeshTooLarge(
            f"entry {name!r} expands {expanded / max(compressed, 1):.0f}x "
            f"({compressed} to {expanded} bytes); at most {limits.max_ratio:.0f}x is accepted"
        )


def _check_total(total: int, size: int, limits: ArchiveLimits) -> None:
    if total > limits.max_total_bytes:
        raise MeshTooLarge(
            f"the archive expands to {total} bytes or more; "
            f"at most {limits.max_total_bytes} are accepted"
        )
    if total >= limits.ratio_min_bytes and total > limits.max_ratio * max(size, 1):
        raise MeshTooLarge(
            f"the archive expands {total / max(size, 1):.0f}x ({size} to {total} bytes); "
            f"at most {limits.max_ratio:.0f}x is accepted"
        )


def _read_entries(
    archive: zipfile.ZipFile,
    entries: dict[str, zipfile.ZipInfo],
    size: int,
    limits: ArchiveLimits,
) -> dict[str, bytes]:
    """Every entry's bytes, read in bounded chunks: the limits hold whatever the headers
    say (``size``: the archive's bytes)."""
    files: dict[str, bytes] = {}
    total = 0
    for name, info in entries.items():
        files[name] = _read_entry(archive, name, info, limits, (total, size))
        total += len(files[name])
    return files


def _read_entry(
    archive: zipfile.ZipFile,
    name: str,
    info: zipfile.ZipInfo,
    limits: ArchiveLimits,
    totals: tuple[int, int],
) -> bytes:
    """One entry's bytes; ``totals``: the bytes read before it and the archive's size."""
    before, size = totals
    chunks: list[bytes] = []
    count = 0
    try:
        with archive.open(info) as stream:
            while chunk := stream.read(_CHUNK):
                count += len(chunk)
                _check_ratio(name, count, info.compress_size, limits)
                _check_total(before + count, size, limits)
                chunks.append(chunk)
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, NotImplementedError) as exc:
        raise MeshError(f"cannot read the archive entry {name!r}: {exc}") from None
    return b"".join(chunks)


def _choose_obj(files: dict[str, bytes], obj_name: str | None) -> str:
    """The OBJ to build: the one named, or the archive's only ``.obj``."""
    if obj_name is not None:
        name = _resolve("", obj_name)
        if name is None or name not in files:
            raise MeshError(f"the archive holds no file {obj_name!r}")
        return name
    objs = sorted(n for n in files if n.lower().endswith(".obj"))
    if not objs:
        raise MeshError("the archive holds no .obj file")
    if len(objs) > 1:
        listed = ", ".join(repr(n) for n in objs[:5]) + (", ..." if len(objs) > 5 else "")
        raise MeshError(
            f"the archive holds {len(objs)} .obj files ({listed}); name the one to build"
        )
    return objs[0]


def _missing_references(archive: Archive) -> list[str]:
    """Warnings for each ``mtllib`` of the OBJ and each ``map_*`` of its MTL files the
    archive lacks."""
    resolver = archive.resolver()
    warnings: list[str] = []
    for mtl in _statements(archive.obj, ("mtllib",)):
        found = resolver.lookup(mtl)
        if found is None:
            warnings.append(f"the OBJ refers to {mtl!r}, which is not in the archive")
            continue
        images = _statements(archive.files[found], ("map_kd", "map_ka", "map_ks", "map_d"))
        warnings.extend(
            f"the MTL refers to {image!r}, which is not in the archive"
            for image in images
            if resolver.lookup(image) is None
        )
    return warnings


def _statements(text: bytes, keys: tuple[str, ...]) -> list[str]:
    """The arguments of each line of ``text`` whose first word is one of ``keys``."""
    found: list[str] = []
    for line in text.decode("utf-8", errors="replace").splitlines():
        words = line.strip().split(maxsplit=1)
        if len(words) == 2 and words[0].lower() in keys and words[1].strip() not in found:
            found.append(words[1].strip())
    return found
