"""Exports of a DAG to other programs' files: OpenVDB, HashDAG and binvox.

Each exporter is a function ``export_X(dag, out, *, limit=None)`` that writes a
:class:`~svdag.DAG` to ``out`` (a path, written whole or not at all, or a binary file)
as it walks the DAG in chunks, never through a dense grid (except binvox, dense by
definition and bounded to 1024^3). ``docs/export.md`` describes each file and how
svdag's voxels, child order and leaf bits map onto it.

- :func:`export_vdb` (``.vdb``): a ``BoolGrid`` and, with colours, a ``Vec3SGrid``
  ``color``, written by svdag (OpenVDB's file format 224); format ``vdb-levelset``:
  ``export_vdb(..., level_set=True)``, a ``FloatGrid`` narrow band level set of the
  voxels' surface, made by OpenVDB's Python module (Debian's ``python3-openvdb``);
- :func:`export_hashdag` (``.basic_dag.dag.bin``) and :func:`export_hashdag_colors`
  (``.basic_dag.uncompressed_colors.bin``): HashDAG's basic DAG and its colours;
- :func:`export_binvox` (``.binvox``).

May import: numpy and :mod:`svdag`'s modules (never the :mod:`svdag` package itself).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Literal

from svdag.dag import DAG
from svdag.export._output import ExportError, ExportTooLarge, MissingDependency, Output
from svdag.export.binvox import MAX_RESOLUTION, binvox_bytes_bound, export_binvox
from svdag.export.hashdag import (
    export_hashdag,
    export_hashdag_colors,
    hashdag_bytes,
    hashdag_colors_bytes,
)
from svdag.export.vdb import (
    export_vdb,
    find_openvdb_python,
    level_set_bytes_estimate,
    vdb_bytes_estimate,
)

__all__ = [
    "EXPORTERS",
    "FORMATS",
    "MAX_RESOLUTION",
    "ExportError",
    "ExportTooLarge",
    "Format",
    "MissingDependency",
    "Output",
    "estimate_bytes",
    "export",
    "export_binvox",
    "export_hashdag",
    "export_hashdag_colors",
    "export_vdb",
    "find_openvdb_python",
]

Format = Literal["vdb", "vdb-levelset", "hashdag", "hashdag-colors", "binvox"]
FORMATS: tuple[Format, ...] = ("vdb", "vdb-levelset", "hashdag", "hashdag-colors", "binvox")

EXPORTERS: dict[str, Callable[..., None]] = {
    "vdb": export_vdb,
    "vdb-levelset": functools.partial(export_vdb, level_set=True),
    "hashdag": export_hashdag,
    "hashdag-colors": export_hashdag_colors,
    "binvox": export_binvox,
}
_SIZES: dict[str, Callable[[DAG], int]] = {
    "vdb": vdb_bytes_estimate,
    "vdb-levelset": level_set_bytes_estimate,
    "hashdag": hashdag_bytes,
    "hashdag-colors": hashdag_colors_bytes,
    "binvox": binvox_bytes_bound,
}


def estimate_bytes(dag: DAG, fmt: str) -> int:
    """The size of ``fmt``'s export of ``dag``: exact for HashDAG, an upper bound for binvox,
    an estimate for VDB and its level set (computed from the DAG, before any export)."""
    return _SIZES[fmt](dag)


def export(dag: DAG, fmt: str, out: Output, *, limit: int | None = None) -> None:
    """Export ``dag`` as ``fmt`` (one of :data:`FORMATS`) to ``out``.

    Raises:
        ValueError: an unknown format.
        ExportError: the export cannot be made (too large, missing colours or program).
    """
    try:
        exporter = EXPORTERS[fmt]
    except KeyError:
        raise ValueError(f"unknown export format {fmt!r}; one of {', '.join(FORMATS)}") from None
    exporter(dag, out, limit=limit)
