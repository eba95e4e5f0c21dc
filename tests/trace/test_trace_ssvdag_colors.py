"""Colours through the SSVDAG tracer (ssvdag_colors.h, ssvdag_colors_simd.h,
tracer/ssvdag_layout.py's counts): the index walk through the mirrors gives each hit
voxel its depth-first index as the host does on the plain DAG, and every kernel returns
the colours the plain tracer returns on the plain DAG of the same voxels, bit for bit."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pyopencl as cl
import pytest
from numpy.typing import NDArray
from svdag_opencl.device import get_context

from svdag.format import DagNodes, decode, encode, to_nodes
from svdag.voxel_order import depth_first_index, depth_first_key
from svdag_service.builder.reduce import dag_from_voxels
from svdag_service.builder.ssvdag_encode import encode_ssvdag
from svdag_service.builder.symmetry import reduce_symmetric
from svdag_service.tracer import layout, render, ssvdag_layout
from svdag_service.tracer import tracing as trace
from tests.trace.test_trace_colors import (
    KERNEL_VARIANTS,
    blobs,
    full_grid,
    random_stream,
    rays_at_voxels,
)
from tests.trace.test_trace_colors import Scene as ColorScene
from tests.trace.test_trace_ssvdag import symmetric_shape

KW: dict[str, Any] = {"origin": (0.0, 0.0, 0.0), "voxel_size": 1.0}


@dataclass(frozen=True)
class Scene(ColorScene):
    """test_trace_colors' scene (voxels in depth-first order, the plain DAG and its
    version 1 file) and the SSVDAG file of the same voxels (no colours: they go with
    load_dag)."""

    ssvdag: bytes


def make_scene(ijk: NDArray[np.int64], depth: int) -> Scene:
    ijk = np.unique(ijk, axis=0).reshape(-1, 3)
    ijk = ijk[np.argsort(depth_first_key(ijk, depth), kind="stable")]
    nodes = dag_from_voxels(ijk, depth)
    ssvdag = encode_ssvdag(reduce_symmetric(nodes), voxels=len(ijk), **KW)
    return Scene(depth, nodes, encode(nodes, voxels=len(ijk), **KW), ijk, ssvdag)


@pytest.fixture(scope="module")
def scenes() -> dict[str, Scene]:
    """Blobs and a shell (few mirrors), and a shape symmetric along x and along y ^ z
    with scattered blobs (mirrors on most pointers)."""
    rng = np.random.default_rng(4)
    mirrored = np.concatenate([symmetric_shape(rng, 8), blobs(rng, 8, 4000)])
    return {"blobs": make_scene(blobs(rng, 10, 60_000), 10), "mirrored": make_scene(mirrored, 8)}


def mirrors_met(data: bytes) -> int:
    """How many pointers of the SSVDAG file carry a mirror (the walk must undo them)."""
    from svdag.ssvdag import read_symmetric

    sym = read_symmetric(decode(data), check_minimal=False)
    return sum(int(np.count_nonzero(lvl.transforms)) for lvl in sym.interior) + int(
        sym.root_transform != 0
    )


def device_indices(data: bytes, voxels: NDArray[np.int32], *, lanes: bool) -> Any:
    """The SSVDAG program's ``voxel_indices`` (or ``voxel_indices_w``) of each set voxel,
    on the device words and counts that load_dag uploads (no stream needed); and the
    DAG's ulong levels."""
    from svdag.ssvdag import read_symmetric

    f = decode(data)
    sym = read_symmetric(f, check_minimal=False)
    dev = get_context()
    words = ssvdag_layout.device_words(f, sym)
    walk, _ = ssvdag_layout.device_counts(dev, f, sym, ssvdag_layout.table_words(f.depth))
    prefixes, prefix64, wide = walk
    mf = cl.mem_flags
    b_words = cl.Buffer(dev.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=words)
    vox = np.ascontiguousarray(voxels, dtype=np.int32)
    b_vox = cl.Buffer(dev.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=vox)
    out = np.empty(len(vox), dtype=np.uint32 if lanes else np.uint64)
    b_out = cl.Buffer(dev.context, mf.WRITE_ONLY, size=max(out.nbytes, 8))
    n = np.int32(len(vox))
    name = "voxel_indices_w" if lanes else "voxel_indices"
    kernel = trace.get_kernel(name, layout.COLOR_OPTIONS, ssvdag_layout.PROGRAM)
    if lanes:
        kernel.set_args(b_words, np.int32(f.depth), prefixes, b_vox, n, b_out)
    else:
        args = (prefixes, prefix64, np.int32(wide), b_vox, n, b_out)
        kernel.set_args(b_words, np.int32(f.depth), *args)
    items = -(-len(vox) // 16) if lanes else len(vox)
    cl.enqueue_nd_range_kernel(dev.queue, kernel, (items,), (1,) if lanes else None)
    cl.enqueue_copy(dev.queue, out, b_out)
    dev.queue.finish()
    return out.astype(np.int64), wide


@pytest.mark.parametrize("name", ["blobs", "mirrored"])
def test_index_walk_through_the_mirrors(scenes: dict[str, Scene], name: str) -> None:
    """Hit voxels of 30k rays, and every set voxel of the mirrored shape: the device
    walk (one a work-item, and 16 in the lanes) gives the host's index on the plain DAG."""
    scene = scenes[name]
    assert mirrors_met(scene.ssvdag) > 10
    rng = np.random.default_rng(1)
    hits = trace.trace_grid(scene.ssvdag, *rays_at_voxels(rng, scene, 30_000))
    voxels = hits.voxel[np.isfinite(hits.t)]
    if name == "mirrored":
        voxels = np.concatenate([voxels, scene.voxels.astype(np.int32)])
    want = depth_first_index(scene.nodes, voxels)
    assert (want >= 0).all()
    for lanes in (False, True):
        got, wide = device_indices(scene.ssvdag, voxels, lanes=lanes)
        assert wide == 0
        np.testing.assert_array_equal(got, want)


def test_index_walk_beyond_2_32_voxels() -> None:
    """The full grid of depth 12 (2^36 voxels, one node a level, invariant under every
    mirror): the top levels' counts are ulongs (prefix64)."""
    depth = 12
    plain = full_grid(depth)
    nodes = to_nodes(decode(plain))
    ssvdag = encode_ssvdag(reduce_symmetric(nodes), voxels=8**depth, **KW)
    voxels = np.random.default_rng(7).integers(0, 1 << depth, (5000, 3)).astype(np.int32)
    voxels[:3] = [[0, 0, 0], [(1 << depth) - 1] * 3, [1, 0, 0]]
    want = depth_first_index(nodes, voxels)
    assert want.max() >= 1 << 32
    got, wide = device_indices(ssvdag, voxels, lanes=False)
    assert wide == 1  # (level 0's pointers: children of 2^33 voxels)
    np.testing.assert_array_equal(got, want)


def assert_same_colors(scene: Scene, stream: bytes, o: Any, d: Any) -> None:
    """Every kernel on the SSVDAG with ``stream``: the plain tracer's t, voxels and colours."""
    want = trace.trace_grid(trace.load_dag(scene.data, colors=stream), o, d, colors=True)
    s_dag = trace.load_dag(scene.ssvdag, colors=stream)
    assert s_dag.colors is not None
    hit = np.isfinite(want.t)
    assert 0 < hit.sum() < len(o)
    for kernel, options in KERNEL_VARIANTS:
        got = trace.trace_grid(s_dag, o, d, kernel=kernel, options=options, colors=True)
        np.testing.assert_array_equal(got.t, want.t)
        np.testing.assert_array_equal(got.voxel, want.voxel)
        assert got.color is not None
        assert want.color is not None
        np.testing.assert_array_equal(got.color, want.color)


@pytest.mark.parametrize("name", ["blobs", "mirrored"])
@pytest.mark.parametrize("error", [0, 8])
def test_hit_colors_match_the_plain_tracer(scenes: dict[str, Scene], name: str, error: int) -> None:
    scene = scenes[name]
    rng = np.random.default_rng(2 + error)
    stream = random_stream(rng, len(scene.voxels), error, chunk_log2=12 if error else 7)
    assert_same_colors(scene, stream, *rays_at_voxels(rng, scene, 40_000))


def test_a_file_with_its_own_colors_and_small_depths() -> None:
    """A version-2 SSVDAG file brings its colours (bytes, or decoded); depths 2 and 3;
    the empty grid."""
    rng = np.random.default_rng(6)
    for depth in (2, 3, 5):
        scene = make_scene(blobs(rng, depth, 40), depth)
        stream = random_stream(rng, len(scene.voxels))
        assert_same_colors(scene, stream, *rays_at_voxels(rng, scene, 3000))
    scene = make_scene(symmetric_shape(rng, 6), 6)
    stream = random_stream(rng, len(scene.voxels), 4)
    own = encode_ssvdag(
        reduce_symmetric(scene.nodes), voxels=len(scene.voxels), **KW, colors=stream
    )
    o, d = rays_at_voxels(rng, scene, 3000)
    want = trace.trace_grid(trace.load_dag(scene.data, colors=stream), o, d, colors=True)
    for source in (own, decode(own)):
        dag = trace.load_dag(source)
        assert dag.colors is not None
        assert dag.colors.max_error == 4
        got = trace.trace_grid(dag, o, d, colors=True)
        assert got.color is not None
        assert want.color is not None
        np.testing.assert_array_equal(got.color, want.color)
    nothing: DagNodes = dag_from_voxels(np.zeros((0, 3), np.int64), 6)
    empty = encode_ssvdag(reduce_symmetric(nothing), voxels=0, **KW)
    dag = trace.load_dag(empty, colors=random_stream(rng, 0))
    hits = trace.trace_grid(dag, np.zeros((5, 3)), np.ones((5, 3)), colors=True)
    assert hits.color is not None
    assert not hits.color.any()
    assert not np.isfinite(hits.t).any()


def test_colours_that_do_not_fit_are_refused_and_cached_with_the_dag(
    scenes: dict[str, Scene],
) -> None:
    scene = scenes["mirrored"]
    rng = np.random.default_rng(9)
    trace.clear_cache()
    bare = trace.load_dag(scene.ssvdag)
    assert not bare.has_colors
    with pytest.raises(ValueError, match="no colours"):
        trace.trace_grid(bare, np.zeros((1, 3)), np.ones((1, 3)), colors=True)
    stream = random_stream(rng, len(scene.voxels))
    dag = trace.load_dag(scene.ssvdag, colors=stream)
    assert dag.colors is not None
    assert trace.cached_payloads() == 2
    assert trace.load_dag(scene.ssvdag, colors=stream).colors is dag.colors
    assert layout.cached_bytes() == int(bare.words.size) + int(dag.words.size) + dag.colors.nbytes
    with pytest.raises(ValueError, match="colours; the DAG has"):
        trace.load_dag(scene.ssvdag, colors=random_stream(rng, len(scene.voxels) + 1))


def test_render_shades_the_same_picture(scenes: dict[str, Scene]) -> None:
    """render.png of the coloured SSVDAG is the coloured plain DAG's, byte for byte."""
    scene = scenes["mirrored"]
    stream = random_stream(np.random.default_rng(3), len(scene.voxels), 8, chunk_log2=9)
    view = (96, 80, 30.0, 25.0, 40.0)
    pictures = [
        render.render_rgb(trace.load_dag(data, colors=stream), *view, ao=2, framing="grid")
        for data in (scene.data, scene.ssvdag)
    ]
    np.testing.assert_array_equal(pictures[0], pictures[1])
    grey = render.render_rgb(scene.ssvdag, *view, ao=2, framing="grid")
    assert (grey != pictures[1]).any()
