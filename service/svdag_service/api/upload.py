"""Streaming ``multipart/form-data`` uploads: the file goes to disk as it arrives.

The file part is hashed (sha256) and counted while it streams into a temporary
file, so an upload over the limit is refused (413) without being held in memory or
written whole. Other fields are small text values.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import Request

from svdag_service.api.bodies import timed_chunks
from svdag_service.api.fields import content_length, echo
from svdag_service.api.problems import Problem, storage_problem
from svdag_service.settings import Settings

MAX_FIELD_BYTES = 4096
MAX_PARTS = 16  # the form has three fields; a few more get their 422 by name
_DRAIN_BYTES = 8 * 1024 * 1024  # read this much past a refused upload so the client sees the 413
HEAD_BYTES = 65536


@dataclass
class Upload:
    """A received form.

    Attributes:
        path: the temporary file holding the file part (the caller moves or deletes it).
        size: its length in bytes.
        sha256: hex digest of its bytes.
        filename: the client's file name, if it sent one.
        head: its first bytes (up to 64 KiB), for type sniffing.
        fields: the other form fields, as text.
    """

    path: Path | None = None
    size: int = 0
    sha256: str = ""
    filename: str | None = None
    head: bytes = b""
    fields: dict[str, str] = field(default_factory=dict)

    def discard(self) -> None:
        if self.path is not None:
            self.path.unlink(missing_ok=True)
            self.path = None


class _FormReader:
    def __init__(self, file_field: str, tmp_dir: Path, max_bytes: int) -> None:
        self.file_field = file_field
        self.tmp_dir = tmp_dir
        self.max_bytes = max_bytes
        self.upload = Upload()
        self.too_large = False
        self.error: str | None = None
        self._header_field = bytearray()
        self._header_value = bytearray()
        self._headers: dict[str, bytes] = {}
        self._name: str | None = None
        self._value = bytearray()
        self._fd: int | None = None
        self._hash = hashlib.sha256()
        self._head = bytearray()
        self._parts = 0

    def callbacks(self) -> dict[str, Any]:
        """The parser's callbacks: this reader's ``on_*`` methods."""
        names = (
            "on_part_begin", "on_part_data", "on_part_end", "on_header_field",
            "on_header_value", "on_header_end", "on_headers_finished",
        )  # fmt: skip
        return {name: getattr(self, name) for name in names}

    def on_part_begin(self) -> None:
        self._parts += 1
        if self._parts > MAX_PARTS and not self.error:
            self.error = f"the form has more than {MAX_PARTS} fields; it takes mesh, depth, bounds"
        self._headers = {}
        self._name = None
        self._value = bytearray()

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._header_field += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._header_value += data[start:end]

    def on_header_end(self) -> None:
        self._headers[bytes(self._header_field).decode("latin-1").lower()] = bytes(
            self._header_value
        )
        self._header_field = bytearray()
        self._header_value = bytearray()

    def on_headers_finished(self) -> None:
        _, params = parse_options_header(self._headers.get("content-disposition", b""))
        name = params.get(b"name")
        self._name = name.decode("utf-8", "replace") if name is not None else None
        if self._name == self.file_field:
            if self._fd is not None or self.upload.path is not None:
                self.error = f"the form has more than one {self.file_field!r} part"
                return
            filename = params.get(b"filename")
            if filename is not None:
                self.upload.filename = os.path.basename(filename.decode("utf-8", "replace"))
            fd, tmp = tempfile.mkstemp(dir=self.tmp_dir, prefix="upload-")
            self._fd = fd
            self.upload.path = Path(tmp)

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        if self.too_large or self.error:
            return
        chunk = data[start:end]
        if self._name == self.file_field and self._fd is not None:
            self.upload.size += len(chunk)
            if self.upload.size > self.max_bytes:
                self.too_large = True
                return
            self._hash.update(chunk)
            if len(self._head) < HEAD_BYTES:
                self._head += chunk[: HEAD_BYTES - len(self._head)]
            view = memoryview(chunk)
            while view:
                view = view[os.write(self._fd, view) :]
        else:
            self._value += chunk
            if len(self._value) > MAX_FIELD_BYTES:
                self.error = (
                    f"form field {echo(self._name or '')} is longer than {MAX_FIELD_BYTES} bytes"
                )

    def on_part_end(self) -> None:
        if self._name == self.file_field and self._fd is not None:
            os.close(self._fd)
            self._fd = None
        elif self._name is not None and not self.error:
            self.upload.fields[self._name] = self._value.decode("utf-8", "replace").strip()

    def finish(self) -> Upload:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        self.upload.sha256 = self._hash.hexdigest()
        self.upload.head = bytes(self._head)
        return self.upload


async def receive_upload(request: Request, settings: Settings, file_field: str = "mesh") -> Upload:
    """Read a multipart form, streaming the part named ``file_field`` to the data
    directory's ``tmp`` (removed again whatever goes wrong).

    Raises:
        Problem: 415 not a multipart form; 413 the file is over ``max_upload_bytes``;
            400 a broken form; 408 the body stalled or took too long.
    """
    boundary = _boundary(request, file_field)
    _check_declared_length(request, settings.max_upload_bytes)
    reader = _FormReader(file_field, settings.tmp_dir, settings.max_upload_bytes)
    parser = MultipartParser(boundary, reader.callbacks())  # type: ignore[arg-type]
    try:
        await _feed(request, settings, reader, parser)
        upload = reader.finish()
    except BaseException:
        reader.finish().discard()
        raise
    if reader.too_large:
        upload.discard()
        raise _too_large(settings.max_upload_bytes)
    try:
        parser.finalize()
    except Exception as exc:
        upload.discard()
        raise Problem(400, f"the multipart form is incomplete: {exc}") from None
    return upload


def _boundary(request: Request, file_field: str) -> bytes:
    """The multipart boundary, or 415 for any other kind of body."""
    ctype, params = parse_options_header(request.headers.get("content-type"))
    boundary = params.get(b"boundary")
    if ctype != b"multipart/form-data" or not boundary:
        raise Problem(
            415,
            "send the mesh as multipart/form-data with a file field named "
            f"{file_field!r} (e.g. curl -F {file_field}=@model.obj)",
        )
    return bytes(boundary)


def _limit_text(max_bytes: int) -> str:
    return f"{max_bytes} bytes ({max_bytes / 2**20:.0f} MiB)"


def _too_large(max_bytes: int) -> Problem:
    return Problem(
        413,
        f"the mesh is larger than the limit of {_limit_text(max_bytes)} (SVDAG_MAX_UPLOAD_BYTES)",
        headers={"Connection": "close"},
    )


def _check_declared_length(request: Request, max_bytes: int) -> None:
    """413 before reading a body whose Content-Length is over the limit (and the form)."""
    length = content_length(request.headers.get("content-length"))
    if length is not None and length > max_bytes + 1024 * 1024:
        raise Problem(
            413,
            f"the upload is {length} bytes; the limit is {_limit_text(max_bytes)} "
            "(SVDAG_MAX_UPLOAD_BYTES)",
            headers={"Connection": "close"},
        )


async def _feed(
    request: Request, settings: Settings, reader: _FormReader, parser: MultipartParser
) -> None:
    """Stream the body into ``parser``; past the size limit, drain a little and stop."""
    drained = 0
    async for chunk in timed_chunks(request, settings.body_idle_seconds, settings.body_max_seconds):
        if reader.too_large:
            drained += len(chunk)
            if drained > _DRAIN_BYTES:
                return
            continue
        try:
            parser.write(chunk)
        except OSError as exc:
            raise storage_problem(exc, "for the upload") from None
        except Exception as exc:
            raise Problem(400, f"the multipart form is malformed: {exc}") from None
        if reader.error:
            raise Problem(422, reader.error)
