"""The build pipeline: mesh → grid → voxelize (OpenCL) → reduce → ``.svdag`` bytes.

Bricks are voxelized and reduced one at a time into shared per-level tables
(:class:`~svdag_service.builder.reduce.DagReducer`), so memory is bounded by the DAG plus
one brick; the top of the tree is built from the brick roots at the end.
"""

from __future__ import annotations

import math
import queue
import resource
import threading
import time
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from svdag import format as svdag_format
from svdag_service import BUILDER_VERSION
from svdag_service.builder.grid import Grid
from svdag_service.builder.mesh import MeshError, load_triangles
from svdag_service.builder.reduce import DagReducer

MIN_DEPTH = 2
MAX_DEPTH_DEFAULT = 17
DEFAULT_DEPTH = 10


def default_brick_depth(depth: int) -> int:
    """Bricks of 1024^3 voxels (a 128 MB leaf grid) up to depth 12, 2048^3 (1 GB) above:
    fewer, larger bricks amortize the per-brick reduction where grids are large."""
    return min(depth, 10 if depth <= 12 else 11)


BRICKS_AHEAD = 1  # voxelized bricks that may wait for the reduction


def in_background(make: Callable[[], Iterator[Any]], ahead: int) -> Generator[Any, None, None]:
    """The items of the iterator ``make()``, produced in a thread of their own.

    At most ``ahead`` items wait between the two threads. An exception in the producer
    is raised here; closing this generator early stops the producer.
    """
    items: queue.Queue[tuple[str, Any]] = queue.Queue(maxsize=max(ahead, 1))
    stop = threading.Event()

    def put(entry: tuple[str, Any]) -> bool:
        while not stop.is_set():
            try:
                items.put(entry, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in make():
                if not put(("item", item)):
                    return
        except BaseException as exc:  # handed to the consumer, raised there
            put(("error", exc))
            return
        put(("end", None))

    thread = threading.Thread(target=produce, name="svdag-voxelize", daemon=True)
    thread.start()
    try:
        while True:
            kind, value = items.get()
            if kind == "end":
                return
            if kind == "error":
                raise value
            yield value
    finally:
        stop.set()
        thread.join()


Progress = Callable[[str, float], None]
"""Called with a stage name (``load``, ``voxelize``, ``reduce``, ``write``) and the
fraction (0..1) of the whole build done."""

# Share of the whole build's progress each stage ends at.
_STAGE_END = {"load": 0.05, "voxelize": 0.9, "reduce": 0.95, "write": 1.0}


@dataclass
class BuildOptions:
    """What to build.

    Attributes:
        depth: the grid is ``2^depth`` voxels a side (``>= 2``).
        bounds: ``(x, y, z, side)``: the grid cube's minimum corner and side, in mesh
            units; by default the cube around the mesh's bounding box, centred on it,
            with side its largest extent. Geometry outside is clipped away.
        brick_depth: bricks of ``2^brick_depth`` voxels a side are voxelized and
            reduced one at a time (2..12; the result does not depend on it);
            ``None`` picks :func:`default_brick_depth`.
    """

    depth: int = DEFAULT_DEPTH
    bounds: tuple[float, float, float, float] | None = None
    brick_depth: int | None = None

    def validate(self, max_depth: int | None = None) -> None:
        """Raise :class:`ValueError` naming the bad option."""
        if not isinstance(self.depth, int) or self.depth < MIN_DEPTH:
            raise ValueError(f"depth must be an integer >= {MIN_DEPTH}, not {self.depth!r}")
        if max_depth is not None and self.depth > max_depth:
            raise ValueError(f"depth {self.depth} is above the maximum {max_depth}")
        if self.bounds is not None:
            if len(self.bounds) != 4 or not all(math.isfinite(b) for b in self.bounds):
                raise ValueError("bounds must be four finite numbers: x, y, z, side")
            if self.bounds[3] <= 0:
                raise ValueError(f"bounds side must be positive, not {self.bounds[3]}")
        if self.brick_depth is not None and not 2 <= self.brick_depth <= 12:
            raise ValueError(f"brick depth must be in 2..12, not {self.brick_depth}")


@dataclass
class BuildResult:
    """A built DAG: the file's bytes and its statistics object.

    Attributes:
        data: the ``.svdag`` file.
        stats: the statistics object (JSON-ready).
        triangles: (m, 3, 3) float64, the triangles it was built from, mesh coordinates
            (for the test rays; not part of the file or the statistics).
    """

    data: bytes
    stats: dict[str, Any] = field(default_factory=dict)
    triangles: NDArray[np.float64] | None = field(default=None, repr=False)


def grid_for(
    triangles: NDArray[np.float64],
    depth: int,
    bounds: tuple[float, float, float, float] | None = None,
) -> Grid:
    """The grid of a build (see :class:`BuildOptions` for the default cube)."""
    n = 1 << depth
    if bounds is not None:
        x, y, z, side = (float(b) for b in bounds)
        problem = svdag_format.grid_problem((x, y, z), side / n, depth)
        if problem is not None:
            raise MeshError(f"bounds {list(bounds)} at depth {depth}: {problem}")
        return Grid(depth=depth, origin=(x, y, z), voxel_size=side / n)
    points = triangles.reshape(-1, 3)
    lo, hi = points.min(axis=0), points.max(axis=0)
    side = float((hi - lo).max())
    if not side > 0:
        raise MeshError("the mesh has zero extent (all vertices coincide); give explicit bounds")
    centre = (lo + hi) / 2
    origin = centre - side / 2
    problem = svdag_format.grid_problem((origin[0], origin[1], origin[2]), side / n, depth)
    if problem is not None:
        raise MeshError(f"the mesh is too small for its distance from the origin: {problem}")
    return Grid(
        depth=depth,
        origin=(float(origin[0]), float(origin[1]), float(origin[2])),
        voxel_size=side / n,
    )


def peak_rss_bytes() -> int:
    """This process's peak resident set size so far, in bytes."""
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def build_mesh(
    source: str | Path | bytes,
    options: BuildOptions,
    *,
    file_type: str | None = None,
    progress: Progress | None = None,
    allow_external: bool = False,
) -> BuildResult:
    """Build the minimal DAG of a mesh file.

    Args:
        source: a path or the file's bytes (see :func:`svdag_service.builder.mesh.load_triangles`).
        options: depth, bounds, brick size.
        file_type: the mesh type when it cannot be told from ``source``.
        progress: called with (stage, fraction of the build done).
        allow_external: let a mesh given by path open the files beside it.

    Raises:
        MeshError: the mesh cannot be read or holds no triangles.
        ValueError: bad options.
    """
    options.validate()
    import trimesh  # noqa: F401  (importing it is start-up, not loading)
    from svdag_opencl.device import get_context

    from svdag_service.builder.voxelize import warm_up

    warm_up(get_context())  # OpenCL set-up stays outside the timings
    start = time.perf_counter()
    triangles = load_triangles(source, file_type, allow_external=allow_external)
    loaded = time.perf_counter()
    if progress is not None:
        progress("load", _STAGE_END["load"])
    result = build_triangles(triangles, options, progress=progress)
    timings = result.stats["timings"]
    timings["load"] = loaded - start
    timings["total"] = time.perf_counter() - start
    return result


def build_triangles(
    triangles: NDArray[np.float64],
    options: BuildOptions,
    *,
    progress: Progress | None = None,
) -> BuildResult:
    """Build the minimal DAG of triangles (n, 3, 3) float64 in mesh coordinates."""
    from svdag_opencl.device import get_context

    from svdag_service.builder.nodetable import DeviceNodeTable
    from svdag_service.builder.voxelize import to_grid, voxelize_grid

    options.validate()
    begin = time.perf_counter()
    device = get_context()
    grid = grid_for(triangles, options.depth, options.bounds)
    depth = grid.depth
    if options.brick_depth is None:
        brick_depth = default_brick_depth(depth)
    else:
        brick_depth = min(options.brick_depth, depth)
    brick_level = depth - brick_depth
    tri = to_grid(triangles, np.asarray(grid.origin), grid.voxel_size)

    reducer = DagReducer(depth, table=lambda width: DeviceNodeTable(device, width))
    brick_codes: list[int] = []
    brick_ids: list[int] = []
    done_share = _STAGE_END["load"]
    span = _STAGE_END["voxelize"] - done_share
    # Bricks are voxelized in a thread of their own, on a queue of their own, while
    # the reduction of the one before goes on: the host's numpy work on one side and
    # the kernels on the other then overlap.
    vox_device = device.fork()
    vox_seconds = [0.0]

    def bricks() -> Iterator[tuple[float, int, NDArray[np.uint64], NDArray[np.uint64]]]:
        fraction = [0.0]

        def on_brick(f: float) -> None:
            fraction[0] = f

        stream = voxelize_grid(vox_device, tri, depth, brick_depth, progress=on_brick)
        while True:
            t0 = time.perf_counter()
            item = next(stream, None)
            vox_seconds[0] += time.perf_counter() - t0
            if item is None:
                return
            yield (fraction[0], *item)

    t_reduce = 0.0
    for fraction, brick_code, codes, masks in in_background(bricks, BRICKS_AHEAD):
        t0 = time.perf_counter()
        _, ids = reducer.add_leaves(codes, masks, brick_level)
        brick_codes.append(brick_code)
        brick_ids.append(int(ids[0]))
        t_reduce += time.perf_counter() - t0
        if progress is not None:
            progress("voxelize", done_share + span * fraction)
    t_vox = vox_seconds[0]

    t0 = time.perf_counter()
    if progress is not None:
        progress("reduce", _STAGE_END["voxelize"])
    if brick_codes:
        _, root = reducer.ascend(
            brick_level,
            np.asarray(brick_codes, dtype=np.uint64),
            np.asarray(brick_ids, dtype=np.int64),
            0,
        )
        dag = reducer.finalize(int(root[0]))
    else:
        dag = reducer.finalize(None)
    t_reduce += time.perf_counter() - t0

    t0 = time.perf_counter()
    if progress is not None:
        progress("write", _STAGE_END["reduce"])
    voxels = dag.voxel_count()
    counts = dag_counts(dag, voxels=voxels, triangles=triangles.shape[0], grid=grid.to_json())
    data = svdag_format.encode(
        dag,
        voxels=voxels,
        origin=grid.origin,
        voxel_size=grid.voxel_size,
        extra={"builder": BUILDER_VERSION, "stats": counts},
    )
    t_write = time.perf_counter() - t0
    if progress is not None:
        progress("write", _STAGE_END["write"])
    stats = dict(counts)
    stats["timings"] = {
        "load": 0.0,
        "voxelize": t_vox,
        "reduce": t_reduce,
        "write": t_write,
        "total": time.perf_counter() - begin,
    }
    stats["peak_rss_bytes"] = peak_rss_bytes()
    stats["device"] = device.description
    return BuildResult(data=data, stats=stats, triangles=triangles)


def dag_counts(
    dag: svdag_format.DagNodes,
    *,
    voxels: int,
    triangles: int | None,
    grid: dict[str, Any],
) -> dict[str, Any]:
    """Counts and sizes of a DAG and of the octree it reduces (docs/format.md's accounting)."""
    svo = dag.svo_level_nodes()
    dag_nodes = dag.level_nodes()
    svo_total = sum(svo)
    dag_total = sum(dag_nodes)
    dag_bytes = 4 * sum(dag.level_words())
    stats: dict[str, Any] = {
        "depth": dag.depth,
        "resolution": 1 << dag.depth,
    }
    if triangles is not None:
        stats["triangles"] = int(triangles)
    stats.update(
        {
            "voxels": int(voxels),
            "grid": grid,
            "levels": [
                {"level": i, "svo_nodes": s, "dag_nodes": d}
                for i, (s, d) in enumerate(zip(svo, dag_nodes, strict=True))
            ],
            "svo_nodes": svo_total,
            "dag_nodes": dag_total,
            "svo_bytes": dag.svo_bytes(),
            "dag_bytes": dag_bytes,
            "reduction": svo_total / dag_total if dag_total else 0.0,
            "bits_per_voxel": 8.0 * dag_bytes / voxels if voxels else 0.0,
        }
    )
    return stats
