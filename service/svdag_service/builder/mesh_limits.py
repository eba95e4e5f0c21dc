"""Declared sizes of a mesh file, checked before the file is parsed.

A few hundred bytes can declare a billion elements: a glTF accessor with no buffer
(zero-filled to its ``count``), a PLY header, a node graph that instances one mesh
2^40 times. :func:`check_declared_sizes` reads only headers and JSON, never the
payload, and refuses a file whose declarations exceed :class:`MeshLimits` (raising
:class:`MeshTooLarge`, HTTP 413) or disagree with the bytes that are there (raising
:class:`~svdag_service.builder.mesh.MeshError`, HTTP 422). What passes takes memory
proportional to the file's size or to the limits.
"""

from __future__ import annotations

import json
import logging
import re
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from svdag_service.builder.mesh_errors import (
    MeshError,
    MeshOutOfMemory,
    MeshReaderMissing,
    MeshTooLarge,
)
from svdag_service.settings import Settings

log = logging.getLogger(__name__)

DEFAULT_MAX_TRIANGLES = 50_000_000
DEFAULT_MAX_TEXTURE_PIXELS = 1 << 26
"""Pixels of one texture a colour build decodes (8192 x 8192: 256 MiB as RGBA8)."""
DEFAULT_MAX_TOTAL_TEXTURE_PIXELS = 1 << 27
"""Pixels of all of a mesh's textures together (512 MiB as RGBA8)."""
VIEW_BYTES_FACTOR = 4
"""glTF buffer views may declare this many times their buffers' bytes in all (each is
copied out of its buffer); accessors as many times their views' bytes."""

_GLB_HEADER = struct.Struct("<4sII")
_GLB_CHUNK = struct.Struct("<II")
_GLB_JSON, _GLB_BIN = 0x4E4F534A, 0x004E4942
_COMPONENT_BYTES = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
_TYPE_COMPONENTS = {
    "SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16,
}  # fmt: skip
_BASE64 = re.compile(r"[A-Za-z0-9+/]*={0,2}")
_PLY_TYPES = {
    "char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2,
    "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4,
    "double": 8, "float64": 8,
}  # fmt: skip
_DIGITS = re.compile(r"[0-9]+")
_OBJ_FACE = re.compile(rb"^[ \t]*f[ \t]([^\r\n]*)", re.MULTILINE)


@dataclass(frozen=True)
class MeshLimits:
    """The largest mesh accepted.

    Attributes:
        triangles: most triangles, counting every instance of a glTF mesh.
        vertices: most vertices (``3 * triangles``: a triangle soup has three each).
        texture_pixels: most pixels of one texture (colour builds decode textures).
        total_texture_pixels: most pixels of all of a mesh's textures together.
    """

    triangles: int = DEFAULT_MAX_TRIANGLES
    texture_pixels: int = DEFAULT_MAX_TEXTURE_PIXELS
    total_texture_pixels: int = DEFAULT_MAX_TOTAL_TEXTURE_PIXELS

    @property
    def vertices(self) -> int:
        return 3 * self.triangles


def configured_limits() -> MeshLimits:
    """The limits of this process's settings (``SVDAG_MAX_MESH_TRIANGLES``)."""
    return MeshLimits(triangles=Settings().max_mesh_triangles)


def reader_failure(exc: BaseException, kind: str) -> MeshError:
    """The error to report when the mesh reader raised ``exc``, which is no parse error
    of the input: a missing module (logged, the server's fault), no memory, or a
    recursion too deep."""
    if isinstance(exc, ImportError):
        log.error("reading a %s mesh needs a missing module: %s", kind, exc)
        return MeshReaderMissing(
            f"the server is missing a component it needs to read {kind.upper()} meshes"
        )
    if isinstance(exc, MemoryError):
        return MeshOutOfMemory(f"the {kind.upper()} mesh needs too much memory to parse")
    return MeshError(f"the {kind.upper()} mesh is nested too deeply to parse")


def check_declared_sizes(data: bytes, kind: str, limits: MeshLimits | None = None) -> None:
    """Refuse ``data`` (a mesh file of type ``kind``) if what it declares is too large
    or does not fit in its bytes; reads headers and JSON only.

    Raises:
        MeshTooLarge: more triangles or vertices than ``limits`` (default: the settings').
        MeshError: declared sizes that disagree with the file (malformed).
    """
    limits = limits or configured_limits()
    checks: dict[str, Callable[[bytes, MeshLimits], None]] = {
        "gltf": _check_gltf,
        "glb": _check_glb,
        "ply": _check_ply,
        "off": _check_off,
        "stl": _check_stl,
        "obj": _check_obj,
    }
    check = checks.get(kind)
    if check is None:
        return
    try:
        check(data, limits)
    except MeshTooLarge:
        raise
    except MeshError as exc:
        raise MeshError(f"cannot parse the {kind.upper()} mesh: {exc}") from None


# ----------------------------------------------------------------------------- helpers


def _cap(what: str, count: int, cap: int, unit: str) -> None:
    if count > cap:
        raise MeshTooLarge(
            f"{what} {count} {unit}; at most {cap} {unit} are accepted "
            "(SVDAG_MAX_MESH_TRIANGLES sets the limit)"
        )


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _int(obj: dict[str, Any], key: str, where: str, default: int | None = None) -> int:
    """``obj[key]`` as a non-negative integer (JSON booleans and floats refused)."""
    value = obj.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise MeshError(f"{where}'s {key} must be a non-negative integer, not {_shown(value)}")
    return value


def _index(obj: dict[str, Any], key: str, where: str, size: int, target: str) -> int:
    value = _int(obj, key, where)
    if value >= size:
        raise MeshError(f"{where} refers to {target} {value}, but there are {size}")
    return value


def _objects(doc: dict[str, Any], key: str) -> list[dict[str, Any]]:
    """The glTF top-level array ``key``, each member a JSON object."""
    value = doc.get(key, [])
    if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
        raise MeshError(f"the glTF's {key!r} must be an array of objects")
    return value


# ----------------------------------------------------------------------------- glTF


def _check_gltf(data: bytes, limits: MeshLimits) -> None:
    doc = _parse_json(data)
    buffers = [_data_uri_length(b, i) for i, b in enumerate(_objects(doc, "buffers"))]
    _check_document(doc, buffers, limits)


def _check_glb(data: bytes, limits: MeshLimits) -> None:
    if len(data) < _GLB_HEADER.size + _GLB_CHUNK.size:
        raise MeshError(f"the GLB file is {len(data)} bytes, shorter than its headers")
    _, _, length = _GLB_HEADER.unpack_from(data)
    if length > len(data):
        raise MeshError(f"the GLB header declares {length} bytes but the file has {len(data)}")
    chunks = list(_glb_chunks(data))
    json_type, json_start, json_length = chunks[0]
    if json_type != _GLB_JSON:
        raise MeshError("the GLB file's first chunk is not its JSON chunk")
    doc = _parse_json(data[json_start : json_start + json_length])
    bins = [size for kind, _, size in chunks[1:] if kind == _GLB_BIN]
    buffers: list[int | None] = []
    for i, buffer in enumerate(_objects(doc, "buffers")):
        if "uri" in buffer:
            buffers.append(_data_uri_length(buffer, i))
        elif bins:
            buffers.append(_declared_fits(buffer, i, bins.pop(0), "the GLB binary chunk"))
        else:
            raise MeshError(f"buffer {i} has no uri and the GLB file has no binary chunk for it")
    _check_document(doc, buffers, limits)


def gltf_json(data: bytes, kind: str) -> tuple[dict[str, Any], list[tuple[int, int, int]]]:
    """The JSON document of a glTF (``kind`` ``"gltf"``) or GLB (``"glb"``) file, and for a
    GLB its chunks as ``(type, offset of the data, length)`` (the JSON chunk first).

    Raises:
        MeshError: not valid JSON, or a GLB whose first chunk is not JSON.
    """
    if kind == "gltf":
        return _parse_json(data), []
    chunks = list(_glb_chunks(data))
    if not chunks or chunks[0][0] != _GLB_JSON:
        raise MeshError("the GLB file's first chunk is not its JSON chunk")
    _, start, length = chunks[0]
    return _parse_json(data[start : start + length]), chunks


def _glb_chunks(data: bytes) -> Iterable[tuple[int, int, int]]:
    """Each GLB chunk as (type, offset of its data, length), every length checked."""
    offset = _GLB_HEADER.size
    while offset + _GLB_CHUNK.size <= len(data):
        length, kind = _GLB_CHUNK.unpack_from(data, offset)
        start = offset + _GLB_CHUNK.size
        if start + length > len(data):
            raise MeshError(
                f"a GLB chunk at byte {offset} declares {length} bytes but "
                f"{len(data) - start} follow"
            )
        yield kind, start, length
        offset = start + length


def _parse_json(text: bytes) -> dict[str, Any]:
    try:
        doc = json.loads(text)
    except RecursionError:
        raise MeshError("the glTF JSON is nested too deeply") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise MeshError(f"the glTF JSON is not valid: {exc}") from None
    if not isinstance(doc, dict):
        raise MeshError("the glTF JSON is not an object")
    return doc


def _data_uri_length(buffer: dict[str, Any], i: int) -> int | None:
    """The bytes of a buffer embedded as a base64 ``data:`` URI (computed from the URI's
    length, not decoded), checked against its byteLength; None for another URI (the
    loader refuses those)."""
    uri = buffer.get("uri")
    if not isinstance(uri, str):
        raise MeshError(f"buffer {i}'s uri must be a string")
    start = uri.find("base64,")
    if start < 0:
        return None
    payload = uri[start + 7 :]
    if len(payload) % 4 or not _BASE64.fullmatch(payload):
        raise MeshError(f"buffer {i}'s data: URI is not valid base64")
    decoded = len(payload) // 4 * 3 - payload.count("=", -2)
    return _declared_fits(buffer, i, decoded, "its data: URI")


def _declared_fits(buffer: dict[str, Any], i: int, actual: int, source: str) -> int:
    """The declared byteLength of buffer ``i``, which ``actual`` bytes must hold (with
    at most 3 bytes of padding)."""
    declared = _int(buffer, "byteLength", f"buffer {i}")
    if not declared <= actual <= declared + 3:
        raise MeshError(f"buffer {i} declares {declared} bytes but {source} holds {actual}")
    return declared


def _check_document(doc: dict[str, Any], buffers: list[int | None], limits: MeshLimits) -> None:
    views = _check_views(doc, buffers)
    counts = _check_accessors(doc, views, limits)
    triangles, vertices = _mesh_sizes(doc, counts)
    total_triangles, total_vertices = _instanced_sizes(doc, triangles, vertices, limits)
    for total, cap, unit in (
        (total_triangles, limits.triangles, "triangles"),
        (total_vertices, limits.vertices, "vertices"),
    ):
        if total > cap:  # totals are clamped to cap + 1
            raise MeshTooLarge(
                f"the glTF's node graph instances its meshes into more than {cap} {unit} "
                "(SVDAG_MAX_MESH_TRIANGLES sets the limit)"
            )


def _check_views(doc: dict[str, Any], buffers: list[int | None]) -> list[int]:
    """Every buffer view's byteLength, each checked to lie in its buffer."""
    lengths: list[int] = []
    for i, view in enumerate(_objects(doc, "bufferViews")):
        where = f"buffer view {i}"
        buffer = _index(view, "buffer", where, len(buffers), "buffer")
        end = _int(view, "byteOffset", where, 0) + _int(view, "byteLength", where)
        size = buffers[buffer]
        if size is not None and end > size:
            raise MeshError(f"{where} ends at byte {end} but buffer {buffer} holds {size} bytes")
        if "byteStride" in view and _int(view, "byteStride", where) == 0:
            raise MeshError(f"{where}'s byteStride must be positive")
        lengths.append(end - _int(view, "byteOffset", where, 0))
    known = sum(size for size in buffers if size is not None)
    if sum(lengths) > VIEW_BYTES_FACTOR * known and all(b is not None for b in buffers):
        raise MeshTooLarge(
            f"the glTF's buffer views declare {sum(lengths)} bytes in all, more than "
            f"{VIEW_BYTES_FACTOR} times the {known} bytes of its buffers"
        )
    return lengths


def _check_accessors(doc: dict[str, Any], views: list[int], limits: MeshLimits) -> list[int]:
    """Every accessor's count, each checked to fit in its buffer view; accessors with no
    view (zero-filled by the loader) are checked against the vertex limit."""
    view_objects = _objects(doc, "bufferViews")
    counts: list[int] = []
    viewed_bytes = zeroed_bytes = 0
    for i, accessor in enumerate(_objects(doc, "accessors")):
        where = f"accessor {i}"
        count = _int(accessor, "count", where)
        element = _element_bytes(accessor, where)
        if "bufferView" in accessor:
            view = _index(accessor, "bufferView", where, len(views), "buffer view")
            stride = view_objects[view].get("byteStride")
            if isinstance(stride, int) and stride < element:
                raise MeshError(f"{where}'s elements of {element} bytes overlap at stride {stride}")
            step = stride if isinstance(stride, int) else element
            end = _int(accessor, "byteOffset", where, 0) + max(count - 1, 0) * step + element
            if count and end > views[view]:
                raise MeshError(
                    f"{where} declares {count} elements but its buffer view holds "
                    f"{views[view]} bytes"
                )
            viewed_bytes += count * element
        else:
            _cap(f"{where} declares", count, limits.vertices, "elements")
            zeroed_bytes += count * element
        counts.append(count)
    _check_accessor_totals(viewed_bytes, sum(views), zeroed_bytes, limits)
    return counts


def _element_bytes(accessor: dict[str, Any], where: str) -> int:
    component = _COMPONENT_BYTES.get(accessor.get("componentType"))  # type: ignore[arg-type]
    components = _TYPE_COMPONENTS.get(accessor.get("type"))  # type: ignore[arg-type]
    if component is None or components is None:
        raise MeshError(
            f"{where} has componentType {_shown(accessor.get('componentType'))} and type "
            f"{_shown(accessor.get('type'))}; glTF 2.0 defines neither"
        )
    return component * components


def _check_accessor_totals(viewed: int, views: int, zeroed: int, limits: MeshLimits) -> None:
    if viewed > VIEW_BYTES_FACTOR * views:
        raise MeshTooLarge(
            f"the glTF's accessors read {viewed} bytes in all, more than "
            f"{VIEW_BYTES_FACTOR} times the {views} bytes of its buffer views"
        )
    if zeroed > 12 * limits.vertices:
        raise MeshTooLarge(
            f"the glTF's accessors without data declare {zeroed} bytes in all; at most "
            f"{12 * limits.vertices} are accepted (SVDAG_MAX_MESH_TRIANGLES sets the limit)"
        )


def _mesh_sizes(doc: dict[str, Any], counts: list[int]) -> tuple[list[int], list[int]]:
    """Triangles and vertices of each glTF mesh, over its primitives."""
    triangles: list[int] = []
    vertices: list[int] = []
    for m, mesh in enumerate(_objects(doc, "meshes")):
        primitives = mesh.get("primitives", [])
        if not isinstance(primitives, list) or not all(isinstance(p, dict) for p in primitives):
            raise MeshError(f"mesh {m}'s primitives must be an array of objects")
        tri = vert = 0
        for p, primitive in enumerate(primitives):
            where = f"mesh {m} primitive {p}"
            attributes = primitive.get("attributes", {})
            if not isinstance(attributes, dict) or "POSITION" not in attributes:
                continue
            position = counts[_index(attributes, "POSITION", where, len(counts), "accessor")]
            corners = position
            if "indices" in primitive:
                corners = counts[_index(primitive, "indices", where, len(counts), "accessor")]
            mode = _int(primitive, "mode", where, 4)
            tri += corners // 3 if mode == 4 else max(corners - 2, 0) if mode in (5, 6) else 0
            vert += position
        triangles.append(tri)
        vertices.append(vert)
    return triangles, vertices


def _instanced_sizes(
    doc: dict[str, Any], triangles: list[int], vertices: list[int], limits: MeshLimits
) -> tuple[int, int]:
    """Triangles and vertices of the flattened scene: every mesh times the paths to it
    from the scenes' roots (or each mesh once, when that is more)."""
    nodes = _objects(doc, "nodes")
    cap = (limits.triangles + 1, limits.vertices + 1)
    under = _node_sizes(nodes, triangles, vertices, cap)
    total_t, total_v = sum(triangles), sum(vertices)
    scene_t = scene_v = 0
    for s, scene in enumerate(_objects(doc, "scenes")):
        roots = scene.get("nodes", [])
        if not isinstance(roots, list):
            raise MeshError(f"scene {s}'s nodes must be an array")
        for r in range(len(roots)):
            root = _index({"node": roots[r]}, "node", f"scene {s}", len(nodes), "node")
            scene_t = min(scene_t + under[root][0], cap[0])
            scene_v = min(scene_v + under[root][1], cap[1])
    return max(total_t, scene_t), max(total_v, scene_v)


def _node_sizes(
    nodes: list[dict[str, Any]],
    triangles: list[int],
    vertices: list[int],
    cap: tuple[int, int],
) -> list[tuple[int, int]]:
    """Triangles and vertices under each node (its mesh and its children's, each child
    as often as it is referenced), clamped to ``cap``: a depth-first walk with memo and
    no recursion; a cycle is an error."""
    children = [_children(node, n, len(nodes)) for n, node in enumerate(nodes)]
    sizes: list[tuple[int, int] | None] = [None] * len(nodes)
    on_path = [False] * len(nodes)
    for start in range(len(nodes)):
        stack = [start]
        while stack:
            n = stack[-1]
            if sizes[n] is not None:
                stack.pop()
                continue
            pending = [c for c in children[n] if sizes[c] is None]
            if pending and not on_path[n]:
                on_path[n] = True
                for c in pending:
                    if on_path[c]:
                        raise _cycle(c)
                stack.extend(pending)
                continue
            sizes[n] = _node_total(nodes[n], n, children[n], sizes, triangles, vertices, cap)
            on_path[n] = False
            stack.pop()
    return [s for s in sizes if s is not None]


def _cycle(node: int) -> MeshError:
    return MeshError(f"node {node} is its own descendant: the node graph has a cycle")


def _children(node: dict[str, Any], n: int, count: int) -> list[int]:
    kids = node.get("children", [])
    if not isinstance(kids, list):
        raise MeshError(f"node {n}'s children must be an array")
    return [_index({"child": k}, "child", f"node {n}", count, "node") for k in kids]


def _node_total(
    node: dict[str, Any],
    n: int,
    kids: list[int],
    sizes: list[tuple[int, int] | None],
    triangles: list[int],
    vertices: list[int],
    cap: tuple[int, int],
) -> tuple[int, int]:
    tri = vert = 0
    if "mesh" in node:
        mesh = _index(node, "mesh", f"node {n}", len(triangles), "mesh")
        tri, vert = triangles[mesh], vertices[mesh]
    for c in kids:
        size = sizes[c]
        if size is None:  # a child pending on this path: only a cycle leaves one
            raise _cycle(c)
        tri, vert = min(tri + size[0], cap[0]), min(vert + size[1], cap[1])
    return tri, vert


# ----------------------------------------------------------------------------- PLY, OFF, STL, OBJ


def _check_ply(data: bytes, limits: MeshLimits) -> None:
    end = data.find(b"end_header")
    if end < 0:
        return  # the reader reports the missing header
    body = data.find(b"\n", end) + 1 or len(data)
    lines = data[:end].decode("latin-1").splitlines()
    formats = [line.split()[1:2] for line in lines if line.split()[:1] == ["format"]]
    binary = any(f and f[0].startswith("binary") for f in formats)
    elements = _ply_elements(lines)
    need = 0
    for name, count, row, properties in elements:
        if name == "face":
            _cap("the PLY header declares", count, limits.triangles, "faces")
        else:
            what = f"the PLY header's element {_shown(name)} declares"
            _cap(what, count, limits.vertices, "rows")
        need += count * (row if binary else 2 * max(properties, 1))
    have = len(data) - body
    if need > have:
        declared = ", ".join(f"{count} {_shown(name)}" for name, count, _, _ in elements)
        raise MeshError(
            f"the PLY header declares {declared} rows, which take at least {need} bytes, "
            f"but {have} bytes follow the header"
        )


def _ply_elements(lines: list[str]) -> list[tuple[str, int, int, int]]:
    """Each PLY element as (name, count, least bytes of a binary row, properties)."""
    elements: list[tuple[str, int, int, int]] = []
    for line in lines:
        words = line.split()
        if words[:1] == ["element"] and len(words) >= 3:
            count = _decimal(words[2])
            if count is None:
                raise MeshError(f"the PLY element {_shown(words[1])} has count {_shown(words[2])}")
            elements.append((words[1], count, 0, 0))
        elif words[:1] == ["property"] and len(words) >= 3 and elements:
            size = _PLY_TYPES.get(words[2] if words[1] == "list" else words[1], 1)
            name, count, row, properties = elements[-1]
            elements[-1] = (name, count, row + size, properties + 1)
    return elements


def _decimal(word: str) -> int | None:
    """A count written in ASCII decimal digits (any beyond 18 digits as 10^18), or None."""
    if not _DIGITS.fullmatch(word):
        return None
    return int(word) if len(word) <= 18 else 10**18


def _check_off(data: bytes, limits: MeshLimits) -> None:
    words: list[str] = []
    for raw in data[:65536].decode("latin-1").splitlines():
        words.extend(raw.split("#", 1)[0].split())
        if len(words) >= 3:
            break
    counts = [_decimal(w) for w in words[1:3]] if words and words[0].endswith("OFF") else []
    if len(counts) < 2 or counts[0] is None or counts[1] is None:
        return  # the reader reports a malformed count line
    vertex_count, face_count = counts[0], counts[1]
    _cap("the OFF header declares", vertex_count, limits.vertices, "vertices")
    _cap("the OFF header declares", face_count, limits.triangles, "faces")
    if 2 * (vertex_count + face_count) > len(data):
        raise MeshError(
            f"the OFF header declares {vertex_count} vertices and {face_count} faces but the "
            f"file has only {len(data)} bytes"
        )


def _check_stl(data: bytes, limits: MeshLimits) -> None:
    if len(data) < 84:
        return
    (count,) = struct.unpack_from("<I", data, 80)
    if len(data) == 84 + 50 * count:
        _cap("the binary STL declares", count, limits.triangles, "triangles")
    elif data[:1024].lstrip()[:5].lower() != b"solid":
        raise MeshError(
            f"the binary STL declares {count} triangles, which take {84 + 50 * count} bytes, "
            f"but the file has {len(data)} bytes"
        )


def _check_obj(data: bytes, limits: MeshLimits) -> None:
    if len(data) // 2 <= limits.triangles:
        return  # a triangle takes at least two bytes of a face line
    triangles = 0
    for face in _OBJ_FACE.finditer(data):
        triangles += max(len(face.group(1).split()) - 2, 0)
    _cap("the OBJ's faces make", triangles, limits.triangles, "triangles")
