"""The colour of a hit, found by the kernels (colors.h, colors_simd.h): the index walk
and the SVCC decode on the device against the host reader (``svdag.voxel_order`` and
``svdag.colors``), on synthetic DAGs with colours.

Most streams here are written by :func:`random_stream` (random blocks of every mode, in
the layout of colors.py's docstring, read back by the host's parser): the reference
encoder takes seconds per thousand voxels, too slow for 100k voxels; a few small
streams come from :func:`svdag.colors.encode` at ``E`` = 0 and 8.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pyopencl as cl
import pytest
from numpy.typing import NDArray
from svdag_opencl.device import get_context

from svdag import colors
from svdag.exceptions import FormatError
from svdag.format import DagNodes, InteriorLevel, decode, encode, to_nodes
from svdag.voxel_order import depth_first_index, depth_first_key
from svdag_service.builder.reduce import dag_from_voxels
from svdag_service.tracer import layout, render
from svdag_service.tracer import tracing as trace

HITS = 100_000
KERNEL_VARIANTS: list[tuple[str, tuple[str, ...]]] = [
    ("simd", ()),
    ("scalar", ()),
    ("simd", ("-DTRACE_NO_GATHER",)),
]

# --- colour streams --------------------------------------------------------------------


def pack_bits(values: NDArray[np.uint64], widths: NDArray[np.int64]) -> bytes:
    """``values[i]`` in ``widths[i]`` bits each, LSB first, zero-padded to a byte."""
    total = int(widths.sum())
    at = np.repeat(np.cumsum(widths) - widths, widths)  # each bit's field start
    bit = np.arange(total) - at
    field = np.repeat(values, widths)
    bits = ((field >> bit.astype(np.uint64)) & np.uint64(1)).astype(np.uint8)
    return np.packbits(bits, bitorder="little").tobytes()


def random_stream(
    rng: np.random.Generator, count: int, error: int = 0, chunk_log2: int = 12
) -> bytes:
    """A valid SVCC stream of ``count`` voxels: random blocks (lengths 1 .. 80, every
    mode, random endpoints and weights), chunks of ``2^chunk_log2`` voxels."""
    k, size = chunk_log2, 1 << chunk_log2
    lengths = rng.integers(1, 81, count + 1)
    cuts = np.unique(np.concatenate([np.cumsum(lengths), np.arange(0, count, size)]))
    starts = cuts[cuts < count] if count else np.zeros(0, np.int64)
    m = len(starts)
    modes = rng.choice(10, m, p=[0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1])
    bits = np.where(modes == 9, 24, modes)
    block_len = np.diff(np.append(starts, count))
    e0 = rng.integers(0, 256, (m, 3))
    e1 = np.where((modes == 0)[:, None], e0, rng.integers(0, 256, (m, 3)))
    e0[modes == 9] = 0
    e1[modes == 9] = 0
    weight_widths = np.repeat(bits, block_len)
    weights = rng.integers(0, 1 << 24, count).astype(np.uint64) & (
        (np.uint64(1) << weight_widths.astype(np.uint64)) - np.uint64(1)
    )
    offsets = np.cumsum(block_len * bits) - block_len * bits
    chunk_of = starts >> k
    chunks = -(-count // size)
    first = np.searchsorted(chunk_of, np.arange(chunks + 1))
    base = offsets[first[:-1]] if chunks else np.zeros(0, np.int64)
    fields = np.column_stack(
        [starts - (chunk_of << k), offsets - base[chunk_of], modes, e0, e1]
    ).astype(np.uint64)
    widths = np.tile(np.array([k, k + 5, 4] + [8] * 6, np.int64), m)
    head = b"SVCC" + bytes([1, k, error, 0])
    head += np.array([count, m, int((block_len * bits).sum())], "<u8").tobytes()
    return b"".join(
        [
            head,
            first.astype("<u8").tobytes(),
            base.astype("<u8").tobytes(),
            pack_bits(fields.reshape(-1), widths),
            pack_bits(weights, weight_widths.astype(np.int64)),
        ]
    )


# --- scenes ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Scene:
    """A synthetic DAG and its voxels in depth-first order."""

    depth: int
    nodes: DagNodes
    data: bytes  # the .svdag file (version 1)
    voxels: NDArray[np.int64]  # (n, 3), depth-first order


def blobs(rng: np.random.Generator, depth: int, count: int) -> NDArray[np.int64]:
    """Dense random blobs, a thin shell and scattered voxels: empty space at every level."""
    n = 1 << depth
    parts = [rng.integers(0, n, (count // 20, 3))]
    for _ in range(6):
        size = max(2, n // 24)
        corner = rng.integers(0, n - size + 1, 3)
        parts.append(np.argwhere(rng.random((size, size, size)) < 0.4) + corner)
    theta, phi = rng.uniform(0, np.pi, count), rng.uniform(0, 2 * np.pi, count)
    shell = (
        0.42
        * n
        * np.stack(
            [np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=1
        )
    )
    parts.append(np.floor(shell + n / 2).astype(np.int64))
    return np.unique(np.concatenate(parts), axis=0).astype(np.int64)


def make_scene(depth: int, count: int, seed: int) -> Scene:
    ijk = blobs(np.random.default_rng(seed), depth, count)
    ijk = ijk[np.argsort(depth_first_key(ijk, depth), kind="stable")]
    nodes = dag_from_voxels(ijk, depth)
    data = encode(nodes, voxels=len(ijk), origin=(0.0, 0.0, 0.0), voxel_size=1.0)
    return Scene(depth, nodes, data, ijk)


def position_colors(ijk: NDArray[np.int64], depth: int) -> NDArray[np.uint8]:
    """Smooth colours of the position, with an 8-voxel checker."""
    p = ijk / float(1 << depth)
    checker = ((ijk >> 3).sum(axis=1) & 1) * 60
    rgb = np.stack([40 + 180 * p[:, 0], 30 + 150 * p[:, 1] + checker, 90 + 0 * p[:, 2]], axis=1)
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


def rays_at_voxels(
    rng: np.random.Generator, scene: Scene, count: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Rays from a sphere around the grid towards random set voxels (grid coordinates);
    one in 20 turned away (a miss)."""
    n = 1 << scene.depth
    pick = scene.voxels[rng.integers(0, len(scene.voxels), count)]
    target = pick + rng.uniform(0.05, 0.95, (count, 3))
    normal = rng.normal(size=(count, 3))
    origins = n / 2 + 1.6 * n * normal / np.linalg.norm(normal, axis=1, keepdims=True)
    directions = target - origins
    directions[: count // 20] *= -1
    return origins, directions


@pytest.fixture(scope="module")
def scene() -> Scene:
    return make_scene(10, 80_000, seed=5)


@pytest.fixture(scope="module")
def streams(scene: Scene) -> dict[str, bytes]:
    rng = np.random.default_rng(11)
    n = len(scene.voxels)
    return {"e0": random_stream(rng, n, 0), "e8": random_stream(rng, n, 8, chunk_log2=7)}


def host_colors(nodes: DagNodes, stream: bytes, voxels: NDArray[np.int32]) -> NDArray[np.uint8]:
    """The host reader's colour of each (set) voxel."""
    index = depth_first_index(nodes, voxels)
    assert (index >= 0).all()
    return colors.decode_at(stream, index)


# --- the index walk ----------------------------------------------------------------------


def device_indices(
    data: bytes, voxels: NDArray[np.int32], *, packed: bool, lanes: bool
) -> tuple[NDArray[np.uint64], int]:
    """The device index walk of each set voxel: ``voxel_indices`` (colors.h) or, with
    ``lanes``, ``voxel_indices_w`` (colors_simd.h); and the DAG's ulong levels."""
    f = decode(data)
    depth = f.depth
    words = np.ascontiguousarray(f.words, dtype=np.uint32)
    levels = list(layout.pointer_levels(words, depth))
    index: Any = None
    device_words = words
    if packed:
        device_words, index = layout.packed_layout(words, depth, levels)
    dev = get_context()
    p32, p64, wide, _ = layout.device_prefixes(dev, words, depth, levels, index, device_words)
    mf = cl.mem_flags
    b_words = cl.Buffer(dev.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=device_words)
    vox = np.ascontiguousarray(voxels, dtype=np.int32)
    b_vox = cl.Buffer(dev.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=vox)
    out = np.empty(len(vox), dtype=np.uint32 if lanes else np.uint64)
    b_out = cl.Buffer(dev.context, mf.WRITE_ONLY, size=out.nbytes)
    options = (*(() if packed else layout.UNPACKED_OPTIONS), *layout.COLOR_OPTIONS)
    n = np.int32(len(vox))
    if lanes:
        kernel = trace.get_kernel("voxel_indices_w", options)
        kernel.set_args(b_words, np.int32(depth), p32, b_vox, n, b_out)
        items = -(-len(vox) // 16)
    else:
        kernel = trace.get_kernel("voxel_indices", options)
        kernel.set_args(b_words, np.int32(depth), p32, p64, np.int32(wide), b_vox, n, b_out)
        items = len(vox)
    cl.enqueue_nd_range_kernel(dev.queue, kernel, (items,), (1,) if lanes else None)
    cl.enqueue_copy(dev.queue, out, b_out)
    dev.queue.finish()
    return out.astype(np.uint64), wide


def test_index_walk_on_100k_hits(scene: Scene) -> None:
    """The device index walk (one voxel a work-item, and 16 in the lanes) gives each
    hit voxel of 100k rays its depth-first index as the host computes it, packed and
    unpacked."""
    rng = np.random.default_rng(1)
    o, d = rays_at_voxels(rng, scene, int(HITS * 1.1))
    hits = trace.trace_grid(scene.data, o, d)
    voxels = hits.voxel[np.isfinite(hits.t)]
    assert len(voxels) >= HITS
    want = depth_first_index(scene.nodes, voxels)
    assert (want >= 0).all()
    for packed in (True, False):
        for lanes in (False, True):
            got, wide = device_indices(scene.data, voxels, packed=packed, lanes=lanes)
            assert wide == 0
            np.testing.assert_array_equal(got.astype(np.int64), want)


def full_grid(depth: int) -> bytes:
    """The full grid: ``8^depth`` voxels (more than 2^32 from depth 11 on)."""
    nodes = dag_from_voxels(np.argwhere(np.ones((4, 4, 4), dtype=bool)), 2)
    full = InteriorLevel(np.array([255], np.uint8), np.zeros(8, np.uint32))
    levels = [full] * (depth - 2)
    nodes = DagNodes(depth, levels, nodes.leaves)
    return encode(nodes, voxels=8**depth, origin=(0.0, 0.0, 0.0), voxel_size=1.0)


def test_index_walk_beyond_2_32_voxels() -> None:
    """The top levels of a DAG of 2^36 voxels take ulong prefixes (prefix64)."""
    depth = 12
    data = full_grid(depth)
    nodes = to_nodes(decode(data))
    voxels = np.random.default_rng(7).integers(0, 1 << depth, (5000, 3)).astype(np.int32)
    voxels[:3] = [[0, 0, 0], [(1 << depth) - 1] * 3, [1, 0, 0]]
    want = depth_first_index(nodes, voxels)
    assert want.max() >= 1 << 32
    for packed in (True, False):
        got, wide = device_indices(data, voxels, packed=packed, lanes=False)
        assert wide == 2  # (levels 0 and 1: nodes of 2^36 and 2^33 voxels)
        np.testing.assert_array_equal(got.astype(np.int64), want)


# --- the decoder -----------------------------------------------------------------------


def decode_on_device(
    stream: bytes, index: NDArray[np.int64], kernel_name: str, options: tuple[str, ...] = ()
) -> NDArray[np.uint8]:
    """The colours of voxels ``index`` of ``stream`` by ``decode_colors`` (one a
    work-item) or ``decode_colors_w`` (16 a work-item, in the lanes)."""
    dev = get_context()
    mf = cl.mem_flags
    at = np.ascontiguousarray(index, dtype=np.uint64)
    b_at = cl.Buffer(dev.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=at)
    out = np.empty((len(at), 3), dtype=np.uint8)
    b_out = cl.Buffer(dev.context, mf.WRITE_ONLY, size=out.nbytes)
    kernel = trace.get_kernel(kernel_name, (*layout.COLOR_OPTIONS, *options))
    b_stream = layout.device_stream(dev, stream)  # (held until the kernel has run)
    kernel.set_args(b_stream, b_at, np.int32(len(at)), b_out)
    lanes = kernel_name != "decode_colors"  # (one work-item a work-group, as trace_rays_simd)
    items = -(-len(at) // 16) if lanes else len(at)
    cl.enqueue_nd_range_kernel(dev.queue, kernel, (items,), (1,) if lanes else None)
    cl.enqueue_copy(dev.queue, out, b_out)
    dev.queue.finish()
    return out


DECODERS = [
    ("decode_colors", ()),
    ("decode_colors_w", ()),
    ("decode_colors_w", ("-DTRACE_NO_GATHER",)),
]


@pytest.mark.parametrize(("count", "error", "chunk_log2"), [(300_000, 0, 12), (200_000, 8, 6),
                                                             (5000, 0, 1), (1, 8, 12)])  # fmt: skip
def test_device_decode_matches_decode_at(count: int, error: int, chunk_log2: int) -> None:
    """The device decoders against colors.decode_at on 100k+ random indices of random
    streams (every mode, chunk sizes 2 .. 4096) and on every block's first and last voxel."""
    rng = np.random.default_rng(count)
    stream = random_stream(rng, count, error, chunk_log2)
    parsed = colors.ColorStream.parse(stream)
    assert parsed.chunk_log2 == chunk_log2
    assert set(parsed.modes.tolist()) == set(range(10)) or count < 100
    ends = np.append(parsed.starts[1:], count) - 1
    index = np.concatenate([rng.integers(0, count, HITS), parsed.starts, ends])
    want = colors.decode_at(stream, index)
    for kernel, options in DECODERS:
        got = decode_on_device(stream, index, kernel, options)
        np.testing.assert_array_equal(got, want, err_msg=f"{kernel} {options}")


def test_device_decode_of_encoder_streams() -> None:
    """Streams of the reference encoder at E = 0 and 8 decode on the device as on the host,
    within E of the colours encoded."""
    depth = 6
    ijk = np.argwhere(np.ones((1 << depth,) * 3, dtype=bool))[:6000]
    rgb = position_colors(ijk, depth)
    index = np.random.default_rng(3).integers(0, len(rgb), HITS)
    for error in (0, 8):
        stream = colors.encode(rgb, error)
        want = colors.decode_at(stream, index)
        assert np.abs(want.astype(int) - rgb[index]).max() <= error
        for kernel, options in DECODERS:
            np.testing.assert_array_equal(decode_on_device(stream, index, kernel, options), want)


def test_block_table_layout_and_size() -> None:
    """A narrow stream's block table (colors.h): per group of 2^GROUP_LOG2 voxels the block
    of its first voxel, then 16 bytes a block (and one), each record the parsed block's
    fields; table_bytes reports it (16 bytes a block, 4 bytes a group, 32 bytes more at
    most)."""
    rng = np.random.default_rng(4)
    stream = random_stream(rng, 20_000, 0, chunk_log2=7)
    parsed = colors.ColorStream.parse(stream)
    assert layout.is_narrow(parsed, stream)
    at = -(-len(stream) // 4) + 2
    table = layout.block_table(parsed, stream, at)
    groups = -(-parsed.count // (1 << layout.GROUP_LOG2))
    records_at = -(-(at + groups + 1) // 4) * 4 - at
    assert table.size == records_at + 4 * (parsed.blocks + 1)
    first = np.minimum(np.arange(groups + 1) << layout.GROUP_LOG2, parsed.count - 1)
    holds = table[: groups + 1].astype(np.int64)
    assert (parsed.starts[holds] <= first).all()
    assert (np.append(parsed.starts, parsed.count)[holds + 1] > first).all()
    records = table[records_at:].reshape(-1, 4).astype(np.int64)
    np.testing.assert_array_equal(records[:-1, 0], parsed.starts)
    bits = np.where(parsed.modes == colors.RAW_MODE, 24, parsed.modes)
    np.testing.assert_array_equal(records[:-1, 2] >> 24, bits)
    e0 = parsed.endpoints[:, 0] @ np.array([1, 256, 65536])
    np.testing.assert_array_equal(records[:-1, 2] & 0xFFFFFF, e0)
    np.testing.assert_array_equal(records[:-1, 3], parsed.endpoints[:, 1] @ [1, 256, 65536])
    assert not records[-1].any()
    scene = make_scene(6, 2000, seed=3)
    other = random_stream(rng, len(scene.voxels))
    dag = trace.load_dag(scene.data, colors=other)
    assert dag.colors is not None
    groups = -(-len(scene.voxels) // (1 << layout.GROUP_LOG2))
    blocks = colors.ColorStream.parse(other).blocks
    padding = dag.colors.table_bytes - 4 * (groups + 1) - 16 * (blocks + 1)
    assert 0 <= padding < 16


# --- tracing with colours ------------------------------------------------------------------


@pytest.mark.parametrize("name", ["e0", "e8"])
@pytest.mark.parametrize("packed", [True, False])
def test_hit_colors_match_host_reader(
    scene: Scene, streams: dict[str, bytes], name: str, packed: bool
) -> None:
    """Every kernel (SIMD, scalar, portable lanes) returns the host reader's colour of
    each hit voxel and 0 for a miss; the hits themselves are those traced without."""
    rng = np.random.default_rng(2)
    o, d = rays_at_voxels(rng, scene, HITS if name == "e0" and packed else 20_000)
    dag = trace.load_dag(scene.data, colors=streams[name], packed=packed)
    assert dag.packed == packed
    plain = trace.trace_grid(dag, o, d)
    assert plain.color is None
    hit = np.isfinite(plain.t)
    assert 0 < hit.sum() < len(o)
    want = host_colors(scene.nodes, streams[name], plain.voxel[hit])
    for kernel, options in KERNEL_VARIANTS:
        hits = trace.trace_grid(dag, o, d, kernel=kernel, options=options, colors=True)
        np.testing.assert_array_equal(hits.voxel, plain.voxel)
        np.testing.assert_array_equal(hits.t, plain.t)
        assert hits.color is not None
        np.testing.assert_array_equal(hits.color[hit], want)
        assert not hits.color[~hit].any()


def test_trace_in_mesh_coordinates_returns_colors(scene: Scene, streams: dict[str, bytes]) -> None:
    """trace() returns colours too, for the far rays it moves as for the others."""
    rng = np.random.default_rng(3)
    o, d = rays_at_voxels(rng, scene, 2000)
    o[:100] -= 1e8 * d[:100] / np.linalg.norm(d[:100], axis=1, keepdims=True)
    dag = trace.load_dag(scene.data, colors=streams["e0"])
    hits = trace.trace(dag, o, d, colors=True)
    hit = np.isfinite(hits.t)
    assert hits.color is not None
    assert hit[:100].any()
    want = host_colors(scene.nodes, streams["e0"], hits.voxel[hit])
    np.testing.assert_array_equal(hits.color[hit], want)
    assert trace.trace(dag, o, d).color is None


def test_small_depths_and_the_empty_grid() -> None:
    """A root that is a leaf (depth 2), small depths, and a grid with no voxel at all."""
    rng = np.random.default_rng(6)
    for depth in (2, 3, 5):
        scene = make_scene(depth, 40, seed=depth)
        stream = random_stream(rng, len(scene.voxels))
        o, d = rays_at_voxels(rng, scene, 3000)
        for packed in (True, False):
            dag = trace.load_dag(scene.data, colors=stream, packed=packed)
            for kernel, options in KERNEL_VARIANTS:
                hits = trace.trace_grid(dag, o, d, kernel=kernel, options=options, colors=True)
                hit = np.isfinite(hits.t)
                assert hits.color is not None
                want = host_colors(scene.nodes, stream, hits.voxel[hit])
                np.testing.assert_array_equal(hits.color[hit], want)
    nothing = dag_from_voxels(np.zeros((0, 3), np.int64), 6)
    empty = encode(nothing, voxels=0, origin=(0.0, 0.0, 0.0), voxel_size=1.0)
    dag = trace.load_dag(empty, colors=random_stream(rng, 0))
    hits = trace.trace_grid(dag, np.zeros((5, 3)), np.ones((5, 3)), colors=True)
    assert hits.color is not None
    assert not np.isfinite(hits.t).any()
    assert not hits.color.any()


def test_version_2_file(scene: Scene, streams: dict[str, bytes]) -> None:
    """A version-2 file brings its own colours (bytes or a decoded SvdagFile)."""
    v2 = encode(
        scene.nodes, voxels=len(scene.voxels), origin=(0.0, 0.0, 0.0), voxel_size=1.0,
        colors=streams["e8"],
    )  # fmt: skip
    rng = np.random.default_rng(8)
    o, d = rays_at_voxels(rng, scene, 5000)
    for source in (v2, decode(v2)):
        dag = trace.load_dag(source)
        assert dag.colors is not None
        assert dag.colors.max_error == 8
        hits = trace.trace_grid(dag, o, d, colors=True)
        hit = np.isfinite(hits.t)
        assert hits.color is not None
        want = host_colors(scene.nodes, streams["e8"], hits.voxel[hit])
        np.testing.assert_array_equal(hits.color[hit], want)


def test_load_dag_with_colors(scene: Scene, streams: dict[str, bytes]) -> None:
    """The colour buffers are part of the cache entry (and its bytes); a stream that does
    not fit the DAG, or is not a stream, is refused; colours need a DAG with colours."""
    trace.clear_cache()
    plain = trace.load_dag(scene.data)
    assert not plain.has_colors
    with pytest.raises(ValueError, match="no colours"):
        trace.trace_grid(plain, np.zeros((1, 3)), np.ones((1, 3)), colors=True)
    dag = trace.load_dag(scene.data, colors=streams["e0"])
    assert dag.colors is not None
    assert dag.colors.count == len(scene.voxels)
    assert dag.colors.max_error == 0
    assert trace.cached_payloads() == 2
    again = trace.load_dag(scene.data, colors=streams["e0"])
    assert again.colors is dag.colors
    assert layout.cached_bytes() == 2 * int(dag.words.size) + dag.colors.nbytes
    rng = np.random.default_rng(9)
    with pytest.raises(ValueError, match="colours; the DAG has"):
        trace.load_dag(scene.data, colors=random_stream(rng, len(scene.voxels) - 1))
    with pytest.raises(FormatError):
        trace.load_dag(scene.data, colors=b"SVCC" + bytes(40))
    with pytest.raises(ValueError, match="DeviceDag"):
        trace.load_dag(dag, colors=streams["e0"])


# --- render.png --------------------------------------------------------------------------

TINTS = np.array([[0.90, 0.62, 0.50], [0.85, 0.85, 0.80], [0.55, 0.68, 0.90]])  # render.h


def srgb_to_linear(c: NDArray[Any]) -> NDArray[np.float64]:
    v = np.asarray(c, dtype=np.float64) / 255.0
    out: NDArray[np.float64] = np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)
    return out


def test_render_shades_the_colors() -> None:
    """A flat-coloured box renders as its colour times the lighting that the tinted
    render (no colours) shows: on each face, albedo x light, gamma 2.2 encoded as
    render_shade does; the background is the same."""
    depth = 5
    ijk = np.argwhere(np.ones((22, 16, 24), dtype=bool)) + np.array([4, 7, 3])
    ijk = ijk[np.argsort(depth_first_key(ijk, depth), kind="stable")]
    data = encode(dag_from_voxels(ijk, depth), voxels=len(ijk), origin=(0.0,) * 3, voxel_size=1.0)
    albedo = np.array([200, 60, 30], dtype=np.uint8)
    stream = colors.encode(np.tile(albedo, (len(ijk), 1)), 0)
    view = (96, 80, 30.0, 25.0, 40.0)
    plain = render.render_rgb(data, *view, shadows=False, ao=0, framing="grid")
    shaded = render.render_rgb(
        trace.load_dag(data, colors=stream), *view, shadows=False, ao=0, framing="grid"
    )
    grid = trace.load_dag(data).grid
    hits = trace.trace_grid(data, *render.camera_rays(grid, *view))
    hit = np.isfinite(hits.t).reshape(80, 96)
    assert 0.05 < hit.mean() < 0.9
    np.testing.assert_array_equal(shaded[~hit], plain[~hit])
    assert (shaded[hit] != plain[hit]).any()
    axis = hits.axis.reshape(80, 96)[hit].astype(np.int64)
    light = (plain[hit][:, 1] / 255.0) ** 2.2 / TINTS[axis, 1]  # (green: no face saturates)
    want = 255 * np.clip(srgb_to_linear(albedo)[None, :] * light[:, None], 0, 1) ** (1 / 2.2)
    np.testing.assert_allclose(shaded[hit], want + 0.5, atol=3)
    # With shadows, ambient occlusion and samples too (secondary rays go without colours).
    lit, grey = (
        render.render_rgb(source, *view, shadows=True, ao=4, samples=2, framing="grid")
        for source in (trace.load_dag(data, colors=stream), data)
    )
    assert (lit[hit] != grey[hit]).any()
    far = ~hit
    far[1:-1, 1:-1] &= ~hit[:-2, 1:-1] & ~hit[2:, 1:-1] & ~hit[1:-1, :-2] & ~hit[1:-1, 2:]
    np.testing.assert_array_equal(lit[far], grey[far])  # (the background, off the edges)
