"""The voxel grid of a build or a file, in mesh coordinates and in grid coordinates.

*Mesh coordinates* are those of the uploaded mesh; *grid coordinates* put voxel
``(i, j, k)`` at the box ``[i, i+1] x [j, j+1] x [k, k+1]``, the grid at
``[0, N]^3``, ``N = 2^depth`` (the ``grid`` header object of docs/format.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray


@dataclass(frozen=True)
class Grid:
    """Where the voxels are: voxel ``(i, j, k)`` spans ``origin + voxel_size * [i, i+1] x ...``.

    Attributes:
        depth: ``D``; the grid is ``N = 2^D`` voxels a side.
        origin: mesh coordinates of the grid's minimum corner.
        voxel_size: edge of a voxel, mesh units.
    """

    depth: int
    origin: tuple[float, float, float]
    voxel_size: float

    @property
    def size(self) -> int:
        """``N``, voxels a side."""
        return 1 << self.depth

    def to_json(self) -> dict[str, Any]:
        """The file header's ``grid`` object."""
        return {"origin": list(self.origin), "voxel_size": self.voxel_size}

    @classmethod
    def from_header(cls, header: dict[str, Any]) -> Grid:
        grid = header["grid"]
        ox, oy, oz = (float(c) for c in grid["origin"])
        return cls(int(header["depth"]), (ox, oy, oz), float(grid["voxel_size"]))

    def to_grid(
        self, origins: ArrayLike, directions: ArrayLike
    ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Mesh-coordinate rays to the kernel's grid-coordinate rays.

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

    def to_mesh(self, points: ArrayLike) -> NDArray[np.float64]:
        """(n, 3) grid coordinates to (n, 3) mesh coordinates, float64."""
        p = np.asarray(points, dtype=np.float64)
        return p * self.voxel_size + np.asarray(self.origin, dtype=np.float64)
