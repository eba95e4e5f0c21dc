"""svdag: sparse voxel DAGs of triangle meshes.

The light package: the ``.svdag`` reader and writer (:mod:`svdag.format`) and the
exceptions (:mod:`svdag.exceptions`); needs only numpy (and httpx for the client).
"""

from svdag.dag import DAG, Grid
from svdag.exceptions import (
    APIError,
    BuildFailed,
    FormatError,
    NotFound,
    SvdagError,
    Timeout,
    TransportError,
)

__version__ = "0.1.0"

__all__ = [
    "DAG",
    "APIError",
    "BuildFailed",
    "FormatError",
    "Grid",
    "NotFound",
    "SvdagError",
    "Timeout",
    "TransportError",
    "__version__",
]
