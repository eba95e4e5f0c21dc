"""Where an export goes: a path (written to a temporary file beside it, then renamed into
place, so that a failed export leaves nothing) or a binary file object the caller owns;
and a bound on the bytes an export may write.

May import: :mod:`svdag.exceptions` only.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from svdag.exceptions import SvdagError

__all__ = ["ExportError", "ExportTooLarge", "MissingDependency", "Output", "Sink", "open_output"]

Output = str | os.PathLike[str] | BinaryIO
"""An export's destination: a file path, or a binary file open for writing."""


class ExportError(SvdagError):
    """An export that cannot be made (the message says why)."""


class ExportTooLarge(ExportError, ValueError):
    """The export would be larger than allowed (its grid or its bytes)."""


class MissingDependency(ExportError, RuntimeError):
    """A program or package the export needs is not installed; the message names it."""


class Sink:
    """A binary writer that counts its bytes and refuses to pass ``limit``.

    Args:
        target: the file to write to.
        limit: most bytes; None: no limit.
    """

    def __init__(self, target: BinaryIO, limit: int | None = None) -> None:
        self.target = target
        self.limit = limit
        self.written = 0

    def write(self, data: bytes | bytearray | memoryview) -> None:
        """Write ``data``.

        Raises:
            ExportTooLarge: the export would pass ``limit`` bytes.
        """
        size = memoryview(data).nbytes
        if self.limit is not None and self.written + size > self.limit:
            raise ExportTooLarge(f"the export is larger than the limit of {self.limit} bytes")
        self.target.write(data)
        self.written += size


@contextlib.contextmanager
def open_output(out: Output, limit: int | None = None) -> Iterator[Sink]:
    """A :class:`Sink` on ``out``.

    A path is written to a temporary file in its folder and renamed onto the path only
    when the block ends without an error (else the temporary file is removed); a file
    object is written as it is, and left open.
    """
    if not isinstance(out, str | os.PathLike):
        yield Sink(out, limit)
        return
    target = Path(out)
    fd, tmp = tempfile.mkstemp(dir=target.parent or ".", prefix=f".{target.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o644)  # mkstemp's 0600 is for secrets; an export is a plain file
        with os.fdopen(fd, "wb") as f:
            yield Sink(f, limit)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
