"""The voxel grid of a DAG or a build: where its ``2^depth`` voxels a side lie.

*Mesh coordinates* are those of the uploaded mesh. *Grid coordinates* count voxels:
voxel ``(i, j, k)`` is the box ``[i, i+1) x [j, j+1) x [k, k+1)``, the grid is
``[0, N]^3`` with ``N = 2^depth``; mesh = ``origin + voxel_size * grid``. A point on
a face shared by two voxels belongs to the upper one (boxes are half-open). The
``.svdag`` header holds ``depth`` and the ``grid`` object ``{"origin", "voxel_size"}``
(docs/format.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["Grid"]


class Grid(NamedTuple):
    """Where the voxel grid lies in mesh coordinates.

    Attributes:
        origin: mesh coordinates of the grid's minimum corner (of voxel ``(0, 0, 0)``).
        voxel_size: edge length of one voxel, in mesh units.
        depth: ``D``; the grid is ``2^D`` voxels a side.
    """

    origin: tuple[float, float, float]
    voxel_size: float
    depth: int

    @property
    def size(self) -> int:
        """``N = 2^depth``, voxels a side."""
        return 1 << self.depth

    @classmethod
    def from_header(cls, header: Mapping[str, Any]) -> Grid:
        """The grid of a ``.svdag`` header (its ``depth`` and ``grid`` members)."""
        grid = header["grid"]
        ox, oy, oz = (float(c) for c in grid["origin"])
        return cls(
            origin=(ox, oy, oz), voxel_size=float(grid["voxel_size"]), depth=int(header["depth"])
        )

    def to_json(self) -> dict[str, Any]:
        """The header's ``grid`` object: ``{"origin": [x, y, z], "voxel_size": s}``."""
        return {"origin": list(self.origin), "voxel_size": self.voxel_size}

    def to_voxel(self, points: ArrayLike) -> NDArray[np.float64]:
        """(..., 3) mesh coordinates -> (..., 3) float voxel coordinates (voxel i is [i, i+1))."""
        p = np.asarray(points, dtype=np.float64)
        out: NDArray[np.float64] = (p - np.asarray(self.origin)) / self.voxel_size
        return out

    def voxel_center(self, ijk: ArrayLike) -> NDArray[np.float64]:
        """(..., 3) integer voxel indices -> (..., 3) mesh coordinates of the voxel centers."""
        v = np.asarray(ijk, dtype=np.float64)
        out: NDArray[np.float64] = np.asarray(self.origin) + (v + 0.5) * self.voxel_size
        return out

    def to_mesh(self, points: ArrayLike) -> NDArray[np.float64]:
        """(n, 3) grid coordinates -> (n, 3) mesh coordinates, float64."""
        p = np.asarray(points, dtype=np.float64)
        return p * self.voxel_size + np.asarray(self.origin, dtype=np.float64)

    def to_grid(
        self, origins: ArrayLike, directions: ArrayLike
    ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Mesh-coordinate rays to the grid-coordinate rays of the OpenCL tracer.

        Args:
            origins: (n, 3) mesh coordinates.
            directions: (n, 3) mesh units per unit of ``t``.

        Returns:
            (n, 3) float32 origins and directions in grid coordinates (voxels), computed
            in float64 and rounded once; ``t`` means the same in both frames.
        """
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        g_o = (o - np.asarray(self.origin, dtype=np.float64)) / self.voxel_size
        g_d = d / self.voxel_size
        # + 0.0 turns -0.0 into +0.0: a zero component is then one sign only.
        return g_o.astype(np.float32), (g_d + 0.0).astype(np.float32)
