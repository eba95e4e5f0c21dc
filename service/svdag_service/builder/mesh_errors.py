"""The errors of reading a mesh, shared by the loader and its size checks."""

from __future__ import annotations


class MeshError(ValueError):
    """The input is not a mesh svdag can voxelize; the message says why."""


class MeshTooLarge(MeshError):
    """The mesh declares (or needs) more than the service accepts: HTTP 413."""


class MeshOutOfMemory(MeshTooLarge):
    """Reading the mesh ran out of memory."""


class MeshReaderMissing(MeshError):
    """The server lacks a component the mesh reader needs (not the mesh's fault)."""
