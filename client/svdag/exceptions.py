"""The exceptions of svdag: one root, a few leaves.

::

    SvdagError                  anything svdag raises on purpose
    ├── FormatError             a .svdag file (or .octree input) that breaks its format
    │                           (also a ValueError)
    ├── TransportError          the server could not be reached or the connection broke
    │   └── Timeout             a request got no answer within the HTTP timeout
    ├── BuildTimeout            a build did not end within the time given to wait for it
    ├── BuildCancelled          the build job was cancelled (DELETE /jobs/{id}) before it ended
    └── APIError                the server answered with an error (problem+json fields)
        ├── NotFound            404: no such job or DAG
        └── BuildFailed         the build job ended `failed` (its message is `detail`)

A :class:`BuildTimeout` says nothing about the connection: the server answered every
poll, the job is still queued or running (and may still finish; ``Job.wait`` again).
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
    """A request got no answer within the HTTP timeout (``Client(timeout=...)``)."""


class BuildTimeout(SvdagError):
    """A build job did not end within the ``timeout`` of ``build`` or ``Job.wait``.

    The job keeps running on the server; its id is in the message.
    """


class BuildCancelled(SvdagError):
    """The build job ended ``cancelled`` (by its owner or an admin) while it was waited for.

    Uploading the mesh again builds it anew; the job id is in the message.
    """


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
