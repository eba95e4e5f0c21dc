"""Fixtures of the export tests: OpenVDB's Python, DAGs to export, a VDB file read back.

The VDB exporter and its reader here need OpenVDB's Python module (Debian's
``python3-openvdb``, for ``/usr/bin/python3``): :func:`openvdb_python` installs it with
apt-get when it is missing (as root, as the Redis fixture does), and the VDB tests are
skipped, saying why, only where it cannot be installed.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from svdag import DAG, colors
from svdag.export import MissingDependency, find_openvdb_python
from svdag.voxel_order import depth_first_key
from svdag_service.builder.pipeline import BuildOptions, build_mesh
from svdag_service.builder.reduce import dag_from_voxels
from tests.paths import MESHES
from tests.system_packages import apt_install

HERE = Path(__file__).resolve().parent
ORIGIN = (-1.5, 0.25, 3.0)
SIZE = 0.125


@pytest.fixture(scope="session")
def openvdb_python() -> str:
    """The Python that imports OpenVDB's module, installing ``python3-openvdb`` if need be."""
    try:
        return find_openvdb_python()
    except MissingDependency:
        find_openvdb_python.cache_clear()
    apt_install("python3-openvdb")
    try:
        return find_openvdb_python()
    except MissingDependency as exc:
        pytest.skip(f"no OpenVDB Python module and none can be installed here: {exc}")


def read_vdb(python: str, path: Path, tmp: Path, *, boxes: bool = False) -> dict[str, Any]:
    """What OpenVDB's own module reads in a ``.vdb`` file (``vdb_dump.py``): ``info`` (per
    grid, as ``vdb_dump`` writes it) and per grid name its active voxels (n, 3) and, for
    vector grids, ``{name}_values`` (n, 3); ``boxes``: tiles not expanded, their boxes
    in ``{name}_tiles`` (t, 6)."""
    out = tmp / f"{path.stem}-dump"
    out.mkdir()
    flags = ["--boxes"] if boxes else []
    subprocess.run(
        [python, str(HERE / "vdb_dump.py"), str(path), str(out), *flags], check=True, timeout=600
    )
    found: dict[str, Any] = {"info": json.loads((out / "info.json").read_text())["grids"]}
    for npy in out.glob("*.npy"):
        found[npy.stem] = np.load(npy)
    return found


def sorted_voxels(voxels: NDArray[np.integer[Any]]) -> NDArray[np.int64]:
    """(n, 3) int64 voxels sorted by x, y, z: equal sets give equal arrays."""
    v = np.asarray(voxels, dtype=np.int64).reshape(-1, 3)
    out: NDArray[np.int64] = v[np.lexsort((v[:, 2], v[:, 1], v[:, 0]))]
    return out


def assert_same_voxels(got: NDArray[np.integer[Any]], expected: NDArray[np.integer[Any]]) -> None:
    """The two (n, 3) arrays hold the same voxels, each once."""
    np.testing.assert_array_equal(sorted_voxels(got), sorted_voxels(expected))


def random_dense(seed: int, depth: int, fill: float) -> NDArray[np.bool_]:
    """A random (N, N, N) grid: clustered voxels, a full 16^3 cube and a full 8^3 one
    (whole subtrees, so that exports make tiles), and a voxel in the far corner."""
    rng = np.random.default_rng(seed)
    n = 1 << depth
    coarse = rng.random((max(1, n // 4),) * 3) < 0.5
    dense = np.kron(coarse, np.ones((4, 4, 4), dtype=bool))[:n, :n, :n]
    dense &= rng.random((n, n, n)) < fill
    if n >= 32:
        dense[16:32, 0:16, 16:32] = True
        dense[0:8, 8:16, 24:32] = True
    dense[-1, -1, -1] = True
    return dense


def paint(voxels: NDArray[np.int64]) -> NDArray[np.uint8]:
    """(n, 3) uint8: a colour per voxel from its position; black where x, y, z % 7 == 0."""
    v = voxels.astype(np.int64)
    rgb = np.stack([7 * v[:, 0] + v[:, 2], 255 - 5 * v[:, 1], 3 * (v[:, 0] + v[:, 1] + v[:, 2])])
    out: NDArray[np.uint8] = (rgb.T % 256).astype(np.uint8)
    out[np.all(v % 7 == 0, axis=1)] = 0
    return out


def dag_of(dense: NDArray[np.bool_], colored: bool = False) -> DAG:
    depth = dense.shape[0].bit_length() - 1
    voxels = np.argwhere(dense)
    stream = None
    if colored:
        ordered = voxels[np.argsort(depth_first_key(voxels, depth), kind="stable")]
        stream = colors.encode(paint(ordered), 0)
    nodes = dag_from_voxels(voxels, depth)
    return DAG.from_nodes(nodes, origin=ORIGIN, voxel_size=SIZE, colors=stream)


@pytest.fixture(scope="session")
def mesh_dag() -> DAG:
    """The bunny at depth 8, built by the project's builder (OpenCL on PoCL)."""
    return DAG.load(build_mesh(MESHES / "stanford_bunny.obj", BuildOptions(depth=8)).data)


@pytest.fixture(scope="session")
def random_dags() -> dict[str, DAG]:
    """Random DAGs of depths 2 to 7, with and without colours, and an empty one."""
    dags = {f"d{d}": dag_of(random_dense(d, d, 0.4 if d < 7 else 0.1)) for d in (2, 3, 5, 7)}
    dags["d5-colors"] = dag_of(random_dense(50, 5, 0.2), colored=True)
    dags["d2-colors"] = dag_of(random_dense(20, 2, 0.6), colored=True)
    dags["full-d5"] = dag_of(np.ones((32, 32, 32), dtype=bool))
    dags["empty-d4"] = dag_of(np.zeros((16, 16, 16), dtype=bool))
    return dags
