"""The HTTP client of the svdag service: :class:`Client` and :class:`AsyncClient`.

Both have the same methods; :class:`AsyncClient`'s are awaitable. The work is in
private modules by concern: :mod:`svdag._flows` (each call written once, sans I/O),
:mod:`svdag._client` and :mod:`svdag._async_client` (running the flows),
:mod:`svdag._jobs` (:class:`Job`, :class:`AsyncJob`), :mod:`svdag._errors` (answers
to exceptions), :mod:`svdag._bodies` (request and answer bodies),
:mod:`svdag._cache` (the ETag cache), :mod:`svdag._progress` (the progress bars).

Errors (:mod:`svdag.exceptions`): :class:`~svdag.TransportError` (no connection,
broken connection) and its :class:`~svdag.Timeout`; :class:`~svdag.APIError` for an
error answer (its problem+json fields), :class:`~svdag.NotFound` for 404 and
:class:`~svdag.BuildFailed` for a build that failed; :class:`~svdag.BuildTimeout` for a
build not ended within the ``timeout`` given to wait for it.
"""

from __future__ import annotations

from svdag._async_client import AsyncClient
from svdag._bodies import MeshInput
from svdag._cache import DagCache as DagCache
from svdag._client import Client
from svdag._config import DEFAULT_BASE_URL
from svdag._config import DEFAULT_TIMEOUT as DEFAULT_TIMEOUT
from svdag._jobs import AsyncJob, Job

__all__ = ["DEFAULT_BASE_URL", "AsyncClient", "AsyncJob", "Client", "Job", "MeshInput"]
