"""The exceptions of svdag: one root, a few leaves.

::

    SvdagError                  anything svdag raises on purpose
    ├── FormatError             a .svdag file (or .octree input) that breaks its format
    ├── TransportError          the server could not be reached or the connection broke
    │   └── Timeout             no answer in time, or a build not finished in time
    └── APIError                the server answered with an error (problem+json fields)
        ├── NotFound            404: no such job or DAG
        └── BuildFailed         the build job ended `failed` (its message is `detail`)
"""

from __future__ import annotations

from typing import Any


class SvdagError(Exception):
    """Root of every exception svdag raises on purpose."""


class FormatError(SvdagError, ValueError):
    """A file that does not follow its format (docs/format.md for .svdag)."""


class TransportError(SvdagError):
    """The request did not reach the server or no full answer came back."""


class Timeout(TransportError):
    """No answer, or no finished build, within the allowed time."""


class APIError(SvdagError):
    """An error answer of the service, with the fields of its problem+json body.

    Attributes:
        status: the HTTP status code.
        title: short summary of the problem type.
        detail: what went wrong, in words a person can act on.
        type: problem type URI (``about:blank`` when the server gave none).
        body: the whole decoded problem object.
    """

    def __init__(
        self,
        status: int,
        title: str,
        detail: str | None = None,
        *,
        type: str = "about:blank",
        body: dict[str, Any] | None = None,
    ) -> None:
        self.status = status
        self.title = title
        self.detail = detail
        self.type = type
        self.body = body or {}
        super().__init__(f"{status} {title}" + (f": {detail}" if detail else ""))


class NotFound(APIError):
    """404: the job or DAG does not exist."""


class BuildFailed(APIError):
    """The build ended ``failed``; ``detail`` holds the job's error message."""
