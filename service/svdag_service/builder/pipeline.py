"""The build pipeline: mesh → grid → voxelize (OpenCL) → reduce → ``.svdag`` bytes.

Bricks are voxelized and reduced one at a time into shared per-level tables
(:class:`~svdag_service.builder.reduce.DagReducer`), so memory is bounded by the DAG plus
one brick; the top of the tree is built from the brick roots at the end.

With ``colors``, each brick's set voxels also get their colours in the voxelization pass
(:mod:`~svdag_service.builder.color_sample`); bricks come in Morton order and each one's
colours in its depth-first order, so they stream, brick after brick, into the colour
encoder (:class:`~svdag_service.builder.color_encode.ColorEncoder`) in the whole DAG's
depth-first voxel order, and the file is version 2 with the encoded stream.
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
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from svdag import format as svdag_format
from svdag.grid import Grid
from svdag_service import BUILDER_VERSION
from svdag_service.builder.grid_inputs import GRID_TYPES
from svdag_service.builder.materials import Material, MeshColors
from svdag_service.builder.mesh import MeshError, load_mesh
from svdag_service.builder.reduce import DagReducer

if TYPE_CHECKING:
    from svdag_opencl.device import Device

    from svdag_service.builder.color_encode import ColorEncoder
    from svdag_service.builder.color_sample import ColorSampler

MIN_DEPTH = 2
DEFAULT_DEPTH = 10
ENCODINGS = ("svdag", "ssvdag")
"""The file's encodings: the plain layout (the default) and the SSVDAG one (docs/format.md)."""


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
    thread = threading.Thread(
        target=_produce, args=(make, items, stop), name="svdag-voxelize", daemon=True
    )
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


def _produce(
    make: Callable[[], Iterator[Any]], items: queue.Queue[tuple[str, Any]], stop: threading.Event
) -> None:
    """:func:`in_background`'s producer thread: ``("item", x)`` for each item of ``make()``,
    then ``("end", None)``, or ``("error", exc)``; it gives up once ``stop`` is set."""
    try:
        for item in make():
            if not _put(items, stop, ("item", item)):
                return
    except BaseException as exc:  # handed to the consumer, raised there
        _put(items, stop, ("error", exc))
        return
    _put(items, stop, ("end", None))


def _put(
    items: queue.Queue[tuple[str, Any]], stop: threading.Event, entry: tuple[str, Any]
) -> bool:
    """Put ``entry`` into ``items`` once there is room; ``False``: ``stop`` came first."""
    while not stop.is_set():
        try:
            items.put(entry, timeout=0.1)
            return True
        except queue.Full:
            continue
    return False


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
        colors: also sample every voxel's colour from the mesh's materials and write a
            version 2 file with the colour stream.
        color_error: with ``colors``, the most any channel of a stored colour may differ
            from the sampled one (0..255; 0: lossless).
        encoding: the file's payload: ``"svdag"`` (the plain DAG) or ``"ssvdag"`` (the DAG
            minimal under the 8 mirrors, :mod:`~svdag_service.builder.ssvdag_encode`);
            both carry colours alike.
    """

    depth: int = DEFAULT_DEPTH
    bounds: tuple[float, float, float, float] | None = None
    brick_depth: int | None = None
    colors: bool = False
    color_error: int = 0
    encoding: str = ENCODINGS[0]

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
        self._validate_colors()
        if self.encoding not in ENCODINGS:
            raise ValueError(
                f"encoding must be one of {', '.join(ENCODINGS)}, not {self.encoding!r}"
            )

    def _validate_colors(self) -> None:
        if not isinstance(self.colors, bool):
            raise ValueError(f"colors must be true or false, not {self.colors!r}")
        error = self.color_error
        if isinstance(error, bool) or not isinstance(error, int) or not 0 <= error <= 255:
            raise ValueError(f"color error must be an integer in 0..255, not {error!r}")
        if error and not self.colors:
            raise ValueError("a color error needs colors")


@dataclass
class BuildResult:
    """A built DAG: the file's bytes and its statistics object.

    Attributes:
        data: the ``.svdag`` file.
        stats: the statistics object (JSON-ready).
        triangles: (m, 3, 3) float64, the triangles it was built from, mesh coordinates
            (for the test rays; not part of the file or the statistics).
        colors: the colour stream written into the file (colour builds), or None.
        voxel_colors: (n, 3) uint8 sRGB, every set voxel's sampled colour in depth-first
            order, when the build was asked to keep them (tests), else None.
    """

    data: bytes
    stats: dict[str, Any] = field(default_factory=dict)
    triangles: NDArray[np.float64] | None = field(default=None, repr=False)
    colors: bytes | None = field(default=None, repr=False)
    voxel_colors: NDArray[np.uint8] | None = field(default=None, repr=False)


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
    keep_voxel_colors: bool = False,
) -> BuildResult:
    """Build the minimal DAG of a mesh file.

    Args:
        source: a path or the file's bytes (see :func:`svdag_service.builder.mesh.load_mesh`;
            a ``.zip`` of an OBJ with its MTL and textures too); with ``file_type`` one of
            :data:`~svdag_service.builder.grid_inputs.GRID_TYPES`, a voxel grid, built at
            ``options.depth`` (at least the grid's own) by
            :func:`~svdag_service.builder.grid_inputs.build_grid`.
        options: depth, bounds, brick size, colours.
        file_type: the mesh type when it cannot be told from ``source``.
        progress: called with (stage, fraction of the build done).
        allow_external: let a mesh given by path open the files beside it.
        keep_voxel_colors: keep the sampled colours in the result (tests).

    Raises:
        MeshError: the mesh cannot be read or holds no triangles.
        ValueError: bad options.
    """
    options.validate()
    if file_type in GRID_TYPES:
        return _build_grid(source, options, file_type, progress)
    import trimesh  # noqa: F401  (importing it is start-up, not loading)
    from svdag_opencl.device import get_context

    from svdag_service.builder.voxelize import warm_up

    warm_up(get_context(), colors=options.colors)  # OpenCL set-up stays outside the timings
    start = time.perf_counter()
    mesh = load_mesh(source, file_type, allow_external=allow_external, colors=options.colors)
    loaded = time.perf_counter()
    if progress is not None:
        progress("load", _STAGE_END["load"])
    result = build_triangles(
        mesh.triangles,
        options,
        progress=progress,
        colors=mesh.colors,
        warnings=mesh.warnings,
        keep_voxel_colors=keep_voxel_colors,
    )
    timings = result.stats["timings"]
    timings["load"] = loaded - start
    timings["total"] = time.perf_counter() - start
    return result


def _build_grid(
    source: str | Path | bytes, options: BuildOptions, kind: str, progress: Progress | None
) -> BuildResult:
    """A grid input's build: no bounds, no colours, the grid's voxels at ``options.depth``."""
    from svdag_service.builder.grid_inputs import build_grid

    if options.bounds is not None or options.colors:
        raise ValueError(f"a {kind} voxel grid is built without bounds or colours")
    result = build_grid(source, kind, options.depth, progress=progress)
    if options.encoding == ENCODINGS[0]:
        return result
    return reencode(result, options.encoding)


def reencode(result: BuildResult, encoding: str) -> BuildResult:
    """A plain build's result written in another encoding (the same header keys but the
    statistics, which become the new file's; the timings and the rest kept)."""
    t0 = time.perf_counter()
    plain = svdag_format.decode(result.data)
    dag = svdag_format.to_nodes(plain)
    extra = {k: v for k, v in plain.header.items() if k in ("builder", "source")}
    triangles = plain.header.get("stats", {}).get("triangles")
    counts, data = encode_dag(
        dag, Grid.from_header(plain.header), triangles=triangles, encoding=encoding, extra=extra
    )
    stats = {**result.stats, **counts}
    stats["timings"]["write"] += time.perf_counter() - t0
    stats["timings"]["total"] += time.perf_counter() - t0
    return BuildResult(data=data, stats=stats, triangles=result.triangles)


@dataclass
class _Bricks:
    """The reduced bricks of a build, in Morton order, and the time they took.

    Attributes:
        codes: each brick's Morton code at the brick level.
        roots: each brick's root node id at the brick level of the reducer's tables.
        voxelize_seconds: time spent voxelizing (the producer thread's).
        reduce_seconds: time spent reducing them into the tables.
    """

    codes: list[int] = field(default_factory=list)
    roots: list[int] = field(default_factory=list)
    voxelize_seconds: float = 0.0
    reduce_seconds: float = 0.0


@dataclass
class _Colors:
    """A colour build's colours on their way: the mesh's colour data, the encoder the
    bricks' colours stream into, the sampler that made them (once the producer has made
    it), and the colours themselves if they are to be kept."""

    mesh: MeshColors
    encoder: ColorEncoder
    sampler: list[ColorSampler] = field(default_factory=list)
    kept: list[NDArray[np.uint8]] | None = None


def build_triangles(
    triangles: NDArray[np.float64],
    options: BuildOptions,
    *,
    progress: Progress | None = None,
    colors: MeshColors | None = None,
    warnings: list[str] | None = None,
    keep_voxel_colors: bool = False,
) -> BuildResult:
    """Build the minimal DAG of triangles (n, 3, 3) float64 in mesh coordinates.

    Args:
        colors: with ``options.colors``, the triangles' colour data (None: every
            triangle the default colour, with a warning).
        warnings: what loading the mesh had to say (into the statistics of a colour build).
        keep_voxel_colors: keep the sampled colours in :attr:`BuildResult.voxel_colors`.
    """
    from svdag_opencl.device import get_context

    from svdag_service.builder.nodetable import DeviceNodeTable
    from svdag_service.builder.voxelize import to_grid

    options.validate()
    begin = time.perf_counter()
    device = get_context()
    grid = grid_for(triangles, options.depth, options.bounds)
    brick_depth = _brick_depth(options, grid.depth)
    tri = to_grid(triangles, np.asarray(grid.origin), grid.voxel_size)
    reducer = DagReducer(grid.depth, table=lambda width: DeviceNodeTable(device, width))
    colouring = _colouring(options, colors, triangles.shape[0], keep_voxel_colors)
    bricks = _reduce_bricks(device, reducer, tri, grid.depth, brick_depth, progress, colouring)

    t0 = time.perf_counter()
    _report(progress, "reduce", _STAGE_END["voxelize"])
    dag = _ascend(reducer, bricks, grid.depth - brick_depth)
    del reducer  # its tables were handed over and freed by finalize: the DAG alone is left
    t_reduce = bricks.reduce_seconds + time.perf_counter() - t0

    t0 = time.perf_counter()
    _report(progress, "write", _STAGE_END["reduce"])
    stream = _finish_colors(colouring, dag.voxel_count())
    counts, data = encode_dag(
        dag,
        grid,
        triangles=triangles.shape[0],
        colors=stream,
        encoding=options.encoding,
        extra={"builder": BUILDER_VERSION},
    )
    del dag
    t_write = time.perf_counter() - t0
    _report(progress, "write", _STAGE_END["write"])
    stats = dict(counts)
    stats["timings"] = {
        "load": 0.0,
        "voxelize": bricks.voxelize_seconds,
        "reduce": t_reduce,
        "write": t_write,
        "total": time.perf_counter() - begin,
    }
    stats["peak_rss_bytes"] = peak_rss_bytes()
    stats["device"] = device.description
    result = BuildResult(data=data, stats=stats, triangles=triangles, colors=stream)
    if colouring is not None:
        stats["colors"] = _color_stats(colouring, stream, options.color_error)
        stats["warnings"] = list(dict.fromkeys([*(warnings or []), *colouring.mesh.warnings]))
        if colouring.kept is not None:
            result.voxel_colors = _joined(colouring.kept)
    return result


def _colouring(
    options: BuildOptions, colors: MeshColors | None, triangles: int, keep: bool
) -> _Colors | None:
    """A colour build's :class:`_Colors` (None without ``options.colors``)."""
    if not options.colors:
        return None
    from svdag_service.builder.color_encode import ColorEncoder
    from svdag_service.builder.materials import DEFAULT_COLOR, default_factor

    if colors is None:
        colors = MeshColors(
            material=np.zeros(triangles, dtype=np.int32),
            materials=[Material(default_factor())],
            warnings=[f"no colour information: the default colour {DEFAULT_COLOR} (sRGB) is used"],
        )
    if colors.count != triangles:
        raise ValueError(f"colour data for {colors.count} triangles, but there are {triangles}")
    return _Colors(colors, ColorEncoder(options.color_error), kept=[] if keep else None)


def _finish_colors(colouring: _Colors | None, voxels: int) -> bytes | None:
    """The colour stream of a colour build (None without colours)."""
    if colouring is None:
        return None
    if colouring.encoder.count != voxels:
        raise RuntimeError(
            f"{colouring.encoder.count} colours were sampled for {voxels} set voxels"
        )
    return colouring.encoder.finish()


def _color_stats(colouring: _Colors, stream: bytes | None, error: int) -> dict[str, Any]:
    """The ``colors`` member of a colour build's statistics."""
    count = colouring.encoder.count
    size = len(stream or b"")
    sampler = colouring.sampler[0] if colouring.sampler else None
    return {
        "count": count,
        "bytes": size,
        "bits_per_voxel": 8.0 * size / count if count else 0.0,
        "max_error": error,
        "encode_seconds": colouring.encoder.encode_seconds,
        "sample_seconds": sampler.seconds if sampler is not None else 0.0,
    }


def _joined(pieces: list[NDArray[np.uint8]]) -> NDArray[np.uint8]:
    out: NDArray[np.uint8] = np.concatenate(pieces) if pieces else np.zeros((0, 3), dtype=np.uint8)
    return out


def _report(progress: Progress | None, stage: str, fraction: float) -> None:
    if progress is not None:
        progress(stage, fraction)


def _brick_depth(options: BuildOptions, depth: int) -> int:
    """The build's brick depth: the option's, at most ``depth``, or the default."""
    if options.brick_depth is None:
        return default_brick_depth(depth)
    return min(options.brick_depth, depth)


def _reduce_bricks(
    device: Device,
    reducer: DagReducer,
    tri: NDArray[np.float64],
    depth: int,
    brick_depth: int,
    progress: Progress | None,
    colouring: _Colors | None = None,
) -> _Bricks:
    """Voxelize the grid brick by brick and reduce each brick into ``reducer``'s tables
    (and, in a colour build, stream its colours into the encoder).

    Bricks are voxelized in a thread of their own, on a queue of their own, while the
    reduction of the one before goes on: the host's numpy work on one side and the
    kernels on the other then overlap.

    Args:
        tri: (n, 3, 3) float64, the triangles in grid coordinates.
    """
    vox_device = device.fork()
    bricks = _Bricks()
    brick_level = depth - brick_depth
    done_share = _STAGE_END["load"]
    span = _STAGE_END["voxelize"] - done_share

    def voxelized() -> Iterator[tuple[Any, ...]]:
        return _voxelized_bricks(vox_device, tri, depth, brick_depth, bricks, colouring)

    for fraction, brick_code, codes, masks, *rgb in in_background(voxelized, BRICKS_AHEAD):
        t0 = time.perf_counter()
        _, ids = reducer.add_leaves(codes, masks, brick_level)
        bricks.codes.append(brick_code)
        bricks.roots.append(int(ids[0]))
        bricks.reduce_seconds += time.perf_counter() - t0
        if colouring is not None:
            colouring.encoder.add(rgb[0])
            if colouring.kept is not None:
                colouring.kept.append(rgb[0])
        _report(progress, "voxelize", done_share + span * fraction)
    return bricks


def _voxelized_bricks(
    device: Device,
    tri: NDArray[np.float64],
    depth: int,
    brick_depth: int,
    bricks: _Bricks,
    colouring: _Colors | None = None,
) -> Iterator[tuple[Any, ...]]:
    """Each brick as ``(fraction of the grid done, Morton code, leaf codes, leaf masks)``
    (see :func:`~svdag_service.builder.voxelize.voxelize_grid`), and its colours last in a
    colour build (:func:`~svdag_service.builder.voxelize.voxelize_grid_colored`), adding
    the time the voxelization took to ``bricks.voxelize_seconds``."""
    from svdag_service.builder.voxelize import voxelize_grid, voxelize_grid_colored

    fraction = [0.0]

    def on_brick(f: float) -> None:
        fraction[0] = f

    stream: Iterator[tuple[Any, ...]]
    if colouring is None:
        stream = voxelize_grid(device, tri, depth, brick_depth, progress=on_brick)
    else:
        stream = voxelize_grid_colored(
            device, tri, colouring.mesh, depth, brick_depth, progress=on_brick,
            sampler=colouring.sampler,
        )  # fmt: skip
    while True:
        t0 = time.perf_counter()
        item = next(stream, None)
        bricks.voxelize_seconds += time.perf_counter() - t0
        if item is None:
            return
        yield (fraction[0], *item)


def _ascend(reducer: DagReducer, bricks: _Bricks, brick_level: int) -> svdag_format.DagNodes:
    """The whole DAG: the levels above the bricks built from their roots."""
    if not bricks.codes:
        return reducer.finalize(None)
    _, root = reducer.ascend(
        brick_level,
        np.asarray(bricks.codes, dtype=np.uint64),
        np.asarray(bricks.roots, dtype=np.int64),
        0,
    )
    return reducer.finalize(int(root[0]))


def encode_dag(
    dag: svdag_format.DagNodes,
    grid: Grid,
    *,
    triangles: int | None,
    colors: bytes | None = None,
    encoding: str = ENCODINGS[0],
    extra: dict[str, Any] | None = None,
) -> tuple[dict[str, Any], bytes]:
    """The statistics and the ``.svdag`` file of a DAG in an encoding.

    ``"svdag"``: the plain file (version 2 with the colour stream ``colors``, version 1
    without; its header's stats are :func:`dag_counts`), statistics those and
    ``encoding``. ``"ssvdag"``: the SSVDAG file
    (:func:`~svdag_service.builder.ssvdag_encode.symmetric_file`, colours too), whose
    statistics add ``svdag_bytes`` (the plain file's payload) and ``symmetry_ratio``.

    Args:
        dag: the plain minimal DAG in canonical order.
        triangles: the mesh's triangle count, or None (not a mesh's DAG).
        extra: more header keys (``"builder"``); ``"stats"`` is the statistics.
    """
    voxels = dag.voxel_count()
    counts = dag_counts(dag, voxels=voxels, triangles=triangles, grid=grid.to_json())
    if encoding == "ssvdag":
        from svdag_service.builder.ssvdag_encode import symmetric_file

        return symmetric_file(dag, grid, {**(extra or {}), "stats": counts}, colors)
    data = svdag_format.encode(
        dag,
        voxels=voxels,
        origin=grid.origin,
        voxel_size=grid.voxel_size,
        extra={**(extra or {}), "stats": counts},
        colors=colors,
    )
    # The file's stats stay those of before encodings existed (a plain build's bytes
    # are unchanged); the statistics served say the encoding.
    return {**counts, "encoding": ENCODINGS[0]}, data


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
