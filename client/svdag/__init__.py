"""svdag: sparse voxel DAGs of triangle meshes.

The light package (numpy, httpx, platformdirs, tqdm): :class:`DAG`, the ``.svdag``
reader and its queries (:mod:`svdag.dag`, format in :mod:`svdag.format`), its
:class:`Grid` (:mod:`svdag.grid`);
:class:`Client` and :class:`AsyncClient`, the HTTP client of the service
(:mod:`svdag.client`); :func:`open_remote`, a stored DAG queried through HTTP ranges
(:mod:`svdag.remote`); the exceptions (:mod:`svdag.exceptions`).

May import: third-party packages only; never :mod:`svdag_opencl` or :mod:`svdag_service`
(``svdag build``/``serve`` load the service's commands by name where it is installed:
:mod:`svdag.cli`). Its modules import one another, never this package itself.
"""

from svdag._async_client import AsyncClient
from svdag._client import Client
from svdag._jobs import AsyncJob, Job
from svdag._version import __version__
from svdag.dag import DAG
from svdag.exceptions import (
    APIError,
    BuildCancelled,
    BuildFailed,
    BuildTimeout,
    FormatError,
    NotFound,
    SvdagError,
    Timeout,
    TransportError,
)
from svdag.grid import Grid
from svdag.remote import open_remote

__all__ = [
    "DAG",
    "APIError",
    "AsyncClient",
    "AsyncJob",
    "BuildCancelled",
    "BuildFailed",
    "BuildTimeout",
    "Client",
    "FormatError",
    "Grid",
    "Job",
    "NotFound",
    "SvdagError",
    "Timeout",
    "TransportError",
    "__version__",
    "open_remote",
]
