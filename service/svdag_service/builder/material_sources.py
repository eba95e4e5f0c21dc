"""What a mesh file says of its materials that trimesh's loaders drop, read before them.

trimesh keeps a material's factor only to 8 bits, forgets glTF samplers (wrap modes) and
MTL texture options, and decodes texture images only when asked. So before trimesh parses
a colour build's mesh, this reads:

- **glTF / GLB**: each material's exact ``baseColorFactor``, its base colour texture's
  sampler (``wrapS``, ``wrapT``) and ``texCoord``; every material is renamed
  ``svdag-material-<i>`` in the bytes trimesh then parses, so that the material trimesh
  hands back names its entry here (geometry is untouched). Texture images whose bytes
  are at hand (GLB buffer views, ``data:`` URIs, files through the resolver) have their
  declared size checked against the limits before anything decodes them.
- **OBJ**: the MTL files it names (through the same resolver as trimesh): ``Kd`` exactly,
  ``map_Kd``'s file and its ``-clamp on`` (clamp both ways; otherwise MTL's repeat); its
  image's declared size is checked likewise.

May import: :mod:`svdag_service.builder.materials`, :mod:`svdag_service.builder.mesh_errors`,
:mod:`svdag_service.builder.mesh_limits`.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import json
import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from svdag_service.builder.materials import (
    WRAP_CLAMP,
    WRAP_MIRROR,
    WRAP_REPEAT,
    TextureBudget,
    image_size,
)
from svdag_service.builder.mesh_limits import gltf_json

__all__ = ["MATERIAL_TAG", "MaterialSources", "SourceMaterial", "read_sources"]

MATERIAL_TAG = "svdag-material-{}"
_GL_WRAP = {10497: WRAP_REPEAT, 33071: WRAP_CLAMP, 33648: WRAP_MIRROR}
_GLB_HEADER = struct.Struct("<4sII")
_GLB_CHUNK = struct.Struct("<II")
_GLB_BIN = 0x004E4942
# MTL texture options and how many arguments each takes (at most; -o, -s, -t: 1 to 3).
_MTL_OPTIONS = {
    "-blendu": 1, "-blendv": 1, "-bm": 1, "-boost": 1, "-cc": 1, "-clamp": 1, "-imfchan": 1,
    "-mm": 2, "-o": 3, "-s": 3, "-t": 3, "-texres": 1, "-type": 1,
}  # fmt: skip


@dataclass(frozen=True)
class SourceMaterial:
    """A material as its file gives it.

    Attributes:
        factor: linear RGB, exact (None: take trimesh's).
        texture: what names its base colour texture (an image index, a file), or None.
        wrap: the texture's wrap modes along u and v.
        notes: warnings to give if the material is used (options that are ignored).
        label: how messages name it (None: by the name trimesh gives it).
    """

    factor: tuple[float, float, float] | None = None
    texture: str | None = None
    wrap: tuple[int, int] = (WRAP_REPEAT, WRAP_REPEAT)
    notes: tuple[str, ...] = ()
    label: str | None = None


@dataclass
class MaterialSources:
    """The file's materials by the name trimesh gives them, and the bytes to parse.

    Attributes:
        data: the mesh file to hand trimesh (a glTF's materials renamed).
        materials: by material name.
    """

    data: bytes
    materials: dict[str, SourceMaterial] = field(default_factory=dict)


def read_sources(data: bytes, kind: str, resolver: Any, budget: TextureBudget) -> MaterialSources:
    """The materials of a mesh file of type ``kind`` (see the module's docstring).

    Args:
        data: the file's bytes (their declared sizes already checked).
        resolver: where the file's other files come from (trimesh's resolver interface).
        budget: the texture limits; images are checked, not counted.

    Raises:
        MeshTooLarge: a texture image declares more pixels than the limits.
        MeshError: a malformed glTF.
    """
    if kind in ("gltf", "glb"):
        return _gltf_sources(data, kind, resolver, budget)
    if kind == "obj":
        return MaterialSources(data, _mtl_materials(data, resolver, budget))
    return MaterialSources(data)


# ----------------------------------------------------------------------------- glTF


def _gltf_sources(data: bytes, kind: str, resolver: Any, budget: TextureBudget) -> MaterialSources:
    doc, chunks = gltf_json(data, kind)
    blobs = _Blobs(doc, data, chunks, resolver)
    found: dict[str, SourceMaterial] = {}
    materials = doc.get("materials", [])
    for i, material in enumerate(materials if isinstance(materials, list) else []):
        if not isinstance(material, dict):
            continue
        source = _gltf_material(doc, i, material, blobs, budget)
        name = material.get("name")
        label = f"{i} ({name!r})" if isinstance(name, str) and name else str(i)
        found[MATERIAL_TAG.format(i)] = dataclasses.replace(source, label=label)
        material["name"] = MATERIAL_TAG.format(i)
    if not found:
        return MaterialSources(data)
    text = json.dumps(doc, separators=(",", ":")).encode()
    renamed = text if kind == "gltf" else _glb_with_json(data, text, chunks)
    return MaterialSources(renamed, found)


def _gltf_material(
    doc: dict[str, Any], i: int, material: dict[str, Any], blobs: _Blobs, budget: TextureBudget
) -> SourceMaterial:
    pbr = material.get("pbrMetallicRoughness")
    pbr = pbr if isinstance(pbr, dict) else {}
    notes: list[str] = []
    factor = _factor(pbr.get("baseColorFactor", [1.0, 1.0, 1.0, 1.0]), f"material {i}", notes)
    info = pbr.get("baseColorTexture")
    if not isinstance(info, dict):
        return SourceMaterial(factor, None, notes=tuple(notes))
    texture = _item(doc, "textures", info.get("index"))
    image = texture.get("source") if texture is not None else None
    sampler = _item(doc, "samplers", texture.get("sampler")) if texture is not None else None
    wrap = _gl_wraps(sampler or {})
    if info.get("texCoord", 0) != 0:
        used = info.get("texCoord")
        notes.append(f"material {i}'s texture uses TEXCOORD_{used}; TEXCOORD_0 is used")
    if isinstance(info.get("extensions"), dict) and "KHR_texture_transform" in info["extensions"]:
        notes.append(f"material {i}'s KHR_texture_transform is ignored")
    if not isinstance(image, int) or isinstance(image, bool):
        return SourceMaterial(factor, f"texture {info.get('index')!r}", wrap, tuple(notes))
    blob = blobs.image(image)
    if blob is not None and (size := image_size(f"image {image}", blob)) is not None:
        budget.check(f"image {image}", *size, spend=False)
    return SourceMaterial(factor, f"image {image}", wrap, tuple(notes))


def _factor(value: Any, where: str, notes: list[str]) -> tuple[float, float, float] | None:
    """A glTF colour factor's RGB, clamped to 0..1; None (with a note) if malformed."""
    if (
        isinstance(value, list)
        and len(value) in (3, 4)
        and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
        and all(math.isfinite(v) for v in value)
    ):
        r, g, b = (min(max(float(v), 0.0), 1.0) for v in value[:3])
        return r, g, b
    notes.append(f"{where}'s baseColorFactor is malformed; its 8-bit value is used")
    return None


def _item(doc: dict[str, Any], key: str, index: Any) -> dict[str, Any] | None:
    """``doc[key][index]`` if it is an object, else None."""
    items = doc.get(key)
    if isinstance(index, bool) or not isinstance(index, int) or not isinstance(items, list):
        return None
    if not 0 <= index < len(items) or not isinstance(items[index], dict):
        return None
    item: dict[str, Any] = items[index]
    return item


def _gl_wraps(sampler: dict[str, Any]) -> tuple[int, int]:
    s = _GL_WRAP.get(sampler.get("wrapS", 10497), WRAP_REPEAT)
    t = _GL_WRAP.get(sampler.get("wrapT", 10497), WRAP_REPEAT)
    return s, t


class _Blobs:
    """The bytes of a glTF's images, where they are at hand."""

    def __init__(
        self,
        doc: dict[str, Any],
        data: bytes,
        chunks: list[tuple[int, int, int]],
        resolver: Any,
    ) -> None:
        self.doc = doc
        self.data = data
        self.bins = [(start, size) for kind, start, size in chunks[1:] if kind == _GLB_BIN]
        self.resolver = resolver

    def image(self, index: int) -> bytes | None:
        image = _item(self.doc, "images", index)
        if image is None:
            return None
        if "bufferView" in image:
            return self._view(image["bufferView"])
        uri = image.get("uri")
        return self._uri(uri) if isinstance(uri, str) else None

    def _view(self, index: Any) -> bytes | None:
        view = _item(self.doc, "bufferViews", index)
        if view is None:
            return None
        buffer = self._buffer(view.get("buffer"))
        offset, length = view.get("byteOffset", 0), view.get("byteLength")
        if buffer is None or not isinstance(offset, int) or not isinstance(length, int):
            return None
        return buffer[offset : offset + length]

    def _buffer(self, index: Any) -> bytes | None:
        buffer = _item(self.doc, "buffers", index)
        if buffer is None:
            return None
        uri = buffer.get("uri")
        if isinstance(uri, str):
            return self._uri(uri)
        if index != 0 or not self.bins:  # buffer 0 without a uri: the GLB's binary chunk
            return None
        start, size = self.bins[0]
        return self.data[start : start + size]

    def _uri(self, uri: str) -> bytes | None:
        if uri.startswith("data:"):
            _, _, payload = uri.partition("base64,")
            try:
                return base64.b64decode(payload, validate=True)
            except (binascii.Error, ValueError):
                return None
        try:
            blob = self.resolver.get(uri)
        except Exception:  # missing or refused: the loader leaves the image out too
            return None
        return blob if isinstance(blob, bytes) else None


def _glb_with_json(data: bytes, text: bytes, chunks: list[tuple[int, int, int]]) -> bytes:
    """The GLB ``data`` with its JSON chunk replaced by ``text`` (padded with spaces)."""
    text += b" " * (-len(text) % 4)
    magic, version, _ = _GLB_HEADER.unpack_from(data)
    parts = [_GLB_CHUNK.pack(len(text), chunks[0][0]), text]
    for kind, start, size in chunks[1:]:
        parts.extend((_GLB_CHUNK.pack(size, kind), data[start : start + size]))
    body = b"".join(parts)
    return _GLB_HEADER.pack(magic, version, _GLB_HEADER.size + len(body)) + body


# ----------------------------------------------------------------------------- MTL


def _mtl_materials(obj: bytes, resolver: Any, budget: TextureBudget) -> dict[str, SourceMaterial]:
    """The materials of every MTL file the OBJ names (the first definition of a name wins,
    as in trimesh)."""
    found: dict[str, SourceMaterial] = {}
    for name in _arguments(obj, "mtllib"):
        try:
            text = resolver.get(name)
        except Exception:  # a missing MTL: the loader goes on without it too
            continue
        if isinstance(text, bytes):
            for key, material in _parse_mtl(text, resolver, budget).items():
                found.setdefault(key, material)
    return found


def _arguments(text: bytes, keyword: str) -> list[str]:
    """The rest of each line of ``text`` that starts with ``keyword``."""
    out: list[str] = []
    for piece in _pieces_holding(text.decode("utf-8", errors="replace"), keyword):
        for line in piece.splitlines():
            words = line.strip().split(maxsplit=1)
            if len(words) == 2 and words[0] == keyword:
                out.append(words[1].strip())
    return out


def _pieces_holding(text: str, word: str) -> Iterator[str]:
    """The pieces of ``text`` between newlines that hold ``word``, in order (where an OBJ
    names its MTL files: its vertex and face lines, most of it, are not split)."""
    at = text.find(word)
    while at >= 0:
        end = text.find("\n", at)
        end = len(text) if end < 0 else end
        yield text[text.rfind("\n", 0, at) + 1 : end]
        at = text.find(word, end)


def _parse_mtl(text: bytes, resolver: Any, budget: TextureBudget) -> dict[str, SourceMaterial]:
    materials: dict[str, dict[str, Any]] = {}
    current: dict[str, Any] | None = None
    for line in text.decode("utf-8", errors="replace").splitlines():
        words = line.strip().split(maxsplit=1)
        if len(words) != 2:
            continue
        key, rest = words[0].lower(), words[1].strip()
        if key == "newmtl":
            current = materials.setdefault(rest, {})
        elif current is not None and key == "kd":
            current["kd"] = _kd(rest)
        elif current is not None and key == "map_kd":
            current["map"] = rest
    return {
        name: _mtl_material(name, fields, resolver, budget) for name, fields in materials.items()
    }


def _kd(text: str) -> tuple[float, float, float] | None:
    try:
        values = [float(v) for v in text.split()[:3]]
    except ValueError:
        return None
    if len(values) == 1:
        values *= 3
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        return None
    r, g, b = (min(max(v, 0.0), 1.0) for v in values)
    return r, g, b


def _mtl_material(
    name: str, fields: dict[str, Any], resolver: Any, budget: TextureBudget
) -> SourceMaterial:
    factor = fields.get("kd")
    statement = fields.get("map")
    if statement is None:
        return SourceMaterial(factor if factor is not None else (1.0, 1.0, 1.0))
    options, file = _map_options(statement)
    notes = tuple(
        f"material {name!r}: map_Kd option {option} is ignored"
        for option in options
        if option not in ("-clamp",)
    )
    wrap = WRAP_CLAMP if options.get("-clamp") == ["on"] else WRAP_REPEAT
    try:
        blob = resolver.get(file)
    except Exception:  # missing: the loader leaves the texture out, the build warns
        blob = None
    if isinstance(blob, bytes) and (size := image_size(repr(file), blob)) is not None:
        budget.check(repr(file), *size, spend=False)
    return SourceMaterial(
        factor if factor is not None else (1.0, 1.0, 1.0), file, (wrap, wrap), notes
    )


def _map_options(statement: str) -> tuple[dict[str, list[str]], str]:
    """The options of a ``map_Kd`` statement and its file name (the rest; with options
    before it, its last word, as :class:`~svdag_service.builder.archive.ArchiveResolver`
    reads it)."""
    words = statement.split()
    options: dict[str, list[str]] = {}
    i = 0
    while i < len(words) - 1 and words[i].lower() in _MTL_OPTIONS:
        option = words[i].lower()
        count = _option_arguments(words, i, _MTL_OPTIONS[option])
        options[option] = [w.lower() for w in words[i + 1 : i + 1 + count]]
        i += 1 + count
    if not options:
        return options, statement
    return options, words[-1]


def _option_arguments(words: list[str], i: int, most: int) -> int:
    """How many of the (at most ``most``) words after option ``words[i]`` are its
    arguments: numbers, or one word for a single-argument option; the file name stays."""
    if most == 1:
        return 1 if i + 1 < len(words) - 1 else 0
    count = 0
    while count < most and i + 1 + count < len(words) - 1:
        try:
            float(words[i + 1 + count])
        except ValueError:
            break
        count += 1
    return count
