"""Declared sizes of mesh files: bombs refused from their headers alone, real meshes
passed (mesh_limits), and the reader's own failures never blamed on the mesh."""

from __future__ import annotations

import base64
import json
import struct
import tracemalloc
from typing import Any

import pytest
import trimesh

from svdag_service.builder.mesh import MeshError, load_triangles
from svdag_service.builder.mesh_errors import MeshReaderMissing, MeshTooLarge
from svdag_service.builder.mesh_limits import MeshLimits, check_declared_sizes
from tests.paths import MESHES

LIMITS = MeshLimits(triangles=50_000_000)
POSITIONS = struct.pack("<9f", 0, 0, 0, 1, 0, 0, 0, 1, 0)


def data_uri(data: bytes) -> str:
    return "data:application/octet-stream;base64," + base64.b64encode(data).decode()


def gltf(**parts: Any) -> dict[str, Any]:
    """A one-triangle glTF (positions embedded as a data: URI), ``parts`` replaced."""
    doc: dict[str, Any] = {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"}],
        "bufferViews": [{"buffer": 0, "byteLength": len(POSITIONS)}],
        "buffers": [{"uri": data_uri(POSITIONS), "byteLength": len(POSITIONS)}],
    }
    doc.update(parts)
    return doc


def glb(doc: dict[str, Any], binary: bytes) -> bytes:
    """A GLB file: header, JSON chunk, BIN chunk."""
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    binary += b"\0" * (-len(binary) % 4)
    length = 12 + 8 + len(text) + 8 + len(binary)
    head = struct.pack("<4sII", b"glTF", 2, length)
    return (
        head
        + struct.pack("<II", len(text), 0x4E4F534A)
        + text
        + struct.pack("<II", len(binary), 0x004E4942)
        + binary
    )


def refuse(data: bytes, kind: str, error: type[MeshError], *words: str) -> str:
    """Assert that the declared-size check raises ``error`` (exactly) naming ``words``,
    allocating little (under 10 MB)."""
    tracemalloc.start()
    try:
        with pytest.raises(MeshError) as info:
            check_declared_sizes(data, kind, LIMITS)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert type(info.value) is error, info.value
    message = str(info.value)
    for word in words:
        assert word in message, (word, message)
    assert peak < 10_000_000
    return message


# ----------------------------------------------------------------------------- glTF and GLB


def test_gltf_accessor_count_beyond_its_view() -> None:
    doc = gltf()
    doc["accessors"][0]["count"] = 10**9
    data = json.dumps(doc).encode()
    assert len(data) < 500
    refuse(data, "gltf", MeshError, "accessor 0 declares 1000000000 elements", "holds 36 bytes")


def test_gltf_accessor_without_view_zero_filled_beyond_the_cap() -> None:
    doc = gltf()
    del doc["accessors"][0]["bufferView"]
    doc["accessors"][0]["count"] = 10**9
    refuse(json.dumps(doc).encode(), "gltf", MeshTooLarge, "accessor 0", "1000000000")


def test_gltf_many_views_of_one_buffer() -> None:
    view = {"buffer": 0, "byteLength": len(POSITIONS)}
    doc = gltf(bufferViews=[view] * 1000)
    refuse(json.dumps(doc).encode(), "gltf", MeshTooLarge, "buffer views declare 36000 bytes")


def test_gltf_view_beyond_its_buffer() -> None:
    doc = gltf(bufferViews=[{"buffer": 0, "byteOffset": 2**40, "byteLength": 36}])
    refuse(json.dumps(doc).encode(), "gltf", MeshError, "buffer view 0 ends at byte")


def test_gltf_data_uri_shorter_than_declared() -> None:
    doc = gltf(buffers=[{"uri": data_uri(POSITIONS), "byteLength": 2**40}])
    refuse(json.dumps(doc).encode(), "gltf", MeshError, "declares 1099511627776 bytes", "36")
    doc = gltf(buffers=[{"uri": "data:;base64,@@@@", "byteLength": 3}])
    refuse(json.dumps(doc).encode(), "gltf", MeshError, "not valid base64")


def test_glb_buffer_of_2_to_the_40_bytes() -> None:
    doc = gltf(buffers=[{"byteLength": 2**40}])
    refuse(glb(doc, POSITIONS), "glb", MeshError, "buffer 0 declares 1099511627776 bytes")


def test_glb_header_and_chunk_lengths() -> None:
    good = glb(gltf(buffers=[{"byteLength": len(POSITIONS)}]), POSITIONS)
    check_declared_sizes(good, "glb", LIMITS)
    longer = good[:8] + struct.pack("<I", 2**31) + good[12:]
    refuse(longer, "glb", MeshError, "declares 2147483648 bytes")
    chunk = good[:12] + struct.pack("<I", 2**31) + good[16:]
    refuse(chunk, "glb", MeshError, "declares 2147483648 bytes", "follow")


def test_node_graph_instancing_a_mesh_2_to_the_40_times() -> None:
    """40 levels of nodes, each with two children both the next level: 2^40 paths."""
    nodes: list[dict[str, Any]] = [{"children": [i + 1, i + 1]} for i in range(40)]
    nodes.append({"mesh": 0})
    data = json.dumps(gltf(nodes=nodes)).encode()
    refuse(data, "gltf", MeshTooLarge, "node graph", "more than 50000000 triangles")


def test_node_graph_shared_nodes_are_counted_once_per_path() -> None:
    nodes: list[dict[str, Any]] = [{"children": [1, 1, 1]}, {"mesh": 0}]
    check_declared_sizes(json.dumps(gltf(nodes=nodes)).encode(), "gltf", MeshLimits(3))
    scenes = [{"nodes": [0, 1]}]
    with pytest.raises(MeshTooLarge, match="more than 3 triangles"):
        check_declared_sizes(
            json.dumps(gltf(nodes=nodes, scenes=scenes)).encode(), "gltf", MeshLimits(3)
        )


@pytest.mark.parametrize(
    "nodes",
    [
        [{"children": [0], "mesh": 0}],
        [{"children": [1]}, {"children": [2]}, {"children": [0], "mesh": 0}],
    ],
)
def test_node_graph_cycle_is_refused(nodes: list[dict[str, Any]]) -> None:
    refuse(json.dumps(gltf(nodes=nodes)).encode(), "gltf", MeshError, "cycle")


def test_node_graph_100000_deep_needs_no_recursion() -> None:
    nodes: list[dict[str, Any]] = [{"children": [i + 1]} for i in range(100_000)]
    nodes.append({"mesh": 0})
    check_declared_sizes(json.dumps(gltf(nodes=nodes)).encode(), "gltf", LIMITS)


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ({"count": -1}, ["count must be a non-negative integer"]),
        ({"count": 3.0}, ["count must be a non-negative integer"]),
        ({"count": True}, ["count must be a non-negative integer"]),
        ({"componentType": 5130}, ["componentType 5130"]),
        ({"bufferView": 7}, ["refers to buffer view 7"]),
    ],
)
def test_malformed_accessors(change: dict[str, Any], words: list[str]) -> None:
    doc = gltf()
    doc["accessors"][0].update(change)
    refuse(json.dumps(doc).encode(), "gltf", MeshError, *words)


def test_gltf_json_nested_deeply() -> None:
    data = b'{"asset": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"
    refuse(data, "gltf", MeshError, "nested too deeply")


# ----------------------------------------------------------------------------- PLY, OFF, STL, OBJ


def test_ply_header_declaring_10_to_the_12_faces() -> None:
    data = (
        b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
        b"property float y\nproperty float z\nelement face 1000000000000\n"
        b"property list uchar int vertex_indices\nend_header\n" + POSITIONS
    )
    refuse(data, "ply", MeshTooLarge, "1000000000000 faces")


@pytest.mark.parametrize("layout", ["binary_little_endian", "ascii"])
def test_ply_counts_beyond_the_data(layout: str) -> None:
    data = (
        f"ply\nformat {layout} 1.0\nelement vertex 1000000\nproperty float x\n"
        "property float y\nproperty float z\nend_header\n"
    ).encode() + POSITIONS
    refuse(data, "ply", MeshError, "1000000 'vertex'", "36 bytes follow")


def test_off_header_counts() -> None:
    refuse(b"OFF\n1000000000000 1 0\n0 0 0\n", "off", MeshTooLarge, "1000000000000 vertices")
    refuse(b"OFF\n# c\n3 1000000 0\n0 0 0\n", "off", MeshError, "1000000 faces", "bytes")


def test_binary_stl_count_disagreeing_with_its_length() -> None:
    data = b"\0" * 80 + struct.pack("<I", 10**9) + b"\0" * 50
    refuse(data, "stl", MeshError, "1000000000 triangles", "134 bytes")
    many = b"\0" * 80 + struct.pack("<I", 2) + b"\0" * 100
    with pytest.raises(MeshTooLarge, match="2 triangles"):
        check_declared_sizes(many, "stl", MeshLimits(1))


def test_obj_polygon_fans_are_counted() -> None:
    face = b"f " + b" ".join(b"1" for _ in range(5000)) + b"\n"
    data = b"v 0 0 0\nv 1 0 0\nv 0 1 0\n" + face
    check_declared_sizes(data, "obj", MeshLimits(5000))
    with pytest.raises(MeshTooLarge, match="4998 triangles"):
        check_declared_sizes(data, "obj", MeshLimits(4000))


# ----------------------------------------------------------------------------- real meshes pass


def _exports() -> list[tuple[str, bytes]]:
    teapot = trimesh.load(MESHES / "teapot.obj", force="mesh", process=False)
    out: list[tuple[str, bytes]] = [("obj", (MESHES / "teapot.obj").read_bytes())]
    out.append(("stl", (MESHES / "adis16480.stl").read_bytes()))
    exports: list[tuple[str, dict[str, Any]]] = [
        ("glb", {}),
        ("gltf", {"embed_buffers": True}),
        ("ply", {"encoding": "binary"}),
        ("ply", {"encoding": "ascii"}),
        ("off", {}),
        ("stl", {}),
        ("stl_ascii", {}),
    ]
    for kind, options in exports:
        exported = teapot.export(file_type=kind, **options)
        if isinstance(exported, dict):  # gltf: {name: bytes}
            exported = exported["model.gltf"]
        data = exported.encode() if isinstance(exported, str) else bytes(exported)
        out.append((kind.removesuffix("_ascii"), data))
    return out


@pytest.mark.parametrize(
    ("kind", "data"), _exports(), ids=lambda v: v if isinstance(v, str) else ""
)
def test_real_meshes_pass(kind: str, data: bytes) -> None:
    check_declared_sizes(data, kind, LIMITS)
    assert load_triangles(data, kind).shape[1:] == (3, 3)


def test_a_glb_instancing_a_mesh_loads() -> None:
    scene = trimesh.Scene()
    box = trimesh.creation.box()
    for x in range(3):
        shift = trimesh.transformations.translation_matrix([2 * x, 0, 0])
        scene.add_geometry(box, node_name=f"box{x}", transform=shift)
    data = scene.export(file_type="glb")
    check_declared_sizes(data, "glb", MeshLimits(36))
    assert load_triangles(data, "glb").shape == (36, 3, 3)


# ----------------------------------------------------------------------------- reader failures


def test_latin1_obj_loads() -> None:
    data = b"# caf\xe9 cr\xe8me\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
    with pytest.raises(UnicodeDecodeError):
        data.decode("utf-8")
    assert load_triangles(data, "obj").shape == (1, 3, 3)


@pytest.mark.parametrize(
    ("raised", "error", "words"),
    [
        (ModuleNotFoundError("No module named 'charset_normalizer'"), MeshReaderMissing,
         ["server is missing a component"]),
        (MemoryError(), MeshTooLarge, ["too much memory"]),
        (RecursionError("maximum recursion depth exceeded"), MeshError, ["nested too deeply"]),
    ],
)  # fmt: skip
def test_reader_failures_are_not_the_users_fault(
    monkeypatch: pytest.MonkeyPatch, raised: BaseException, error: type[MeshError], words: list[str]
) -> None:
    def fail(*args: object, **kwargs: object) -> None:
        raise raised

    monkeypatch.setattr(trimesh, "load", fail)
    with pytest.raises(error) as info:
        load_triangles(b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "obj")
    message = str(info.value)
    for word in words:
        assert word in message
    assert "charset_normalizer" not in message
    assert "recursion" not in message
