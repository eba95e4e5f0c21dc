"""Coloured test scenes made at test time: a hand-written GLB (so that samplers, factors
and COLOR_0 are exactly what the test says), UV spheres, PNG textures, zips."""

from __future__ import annotations

import io
import json
import struct
import zipfile

import numpy as np
from numpy.typing import NDArray
from PIL import Image

GL_REPEAT, GL_CLAMP, GL_MIRROR = 10497, 33071, 33648


def png(pixels: NDArray[np.uint8]) -> bytes:
    """A PNG of (h, w, 3 or 4) uint8 pixels."""
    out = io.BytesIO()
    Image.fromarray(pixels).save(out, format="PNG")
    return out.getvalue()


def quadrants(size: int, colours: list[tuple[int, int, int]]) -> NDArray[np.uint8]:
    """A size x size RGBA image in four quadrants: top left, top right, bottom left,
    bottom right."""
    out = np.zeros((size, size, 4), dtype=np.uint8)
    out[..., 3] = 255
    h = size // 2
    for i, (rows, cols) in enumerate(
        ((slice(0, h), slice(0, h)), (slice(0, h), slice(h, size)),
         (slice(h, size), slice(0, h)), (slice(h, size), slice(h, size)))
    ):  # fmt: skip
        out[rows, cols, :3] = colours[i]
    return out


def uv_sphere(
    centre: tuple[float, float, float], radius: float, n_u: int = 48, n_v: int = 24
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
    """A latitude-longitude sphere with a seam column of its own: vertices (n, 3),
    faces (m, 3), UVs (n, 2) (u along the longitude, v up from the south pole)."""
    u = np.linspace(0.0, 1.0, n_u + 1)
    v = np.linspace(0.0, 1.0, n_v + 1)
    uu, vv = np.meshgrid(u, v)
    theta, phi = 2 * np.pi * uu, np.pi * (vv - 0.5)
    xyz = np.stack([np.cos(phi) * np.cos(theta), np.cos(phi) * np.sin(theta), np.sin(phi)], -1)
    vertices = np.asarray(centre) + radius * xyz.reshape(-1, 3)
    uv = np.stack([uu, vv], -1).reshape(-1, 2)
    faces = []
    for i in range(n_v):
        for j in range(n_u):
            a, b = i * (n_u + 1) + j, i * (n_u + 1) + j + 1
            c, d = a + n_u + 1, b + n_u + 1
            faces += [(a, b, d), (a, d, c)]
    return vertices, np.asarray(faces, dtype=np.int64), uv


def glb(
    positions: NDArray[np.floating],
    faces: NDArray[np.integer],
    *,
    uv: NDArray[np.floating] | None = None,
    colors: NDArray[np.floating] | None = None,
    image: bytes | None = None,
    factor: tuple[float, float, float, float] | None = None,
    wrap: tuple[int, int] = (GL_REPEAT, GL_REPEAT),
) -> bytes:
    """A GLB of one primitive: float32 positions, uint32 indices, TEXCOORD_0 (``uv`` with v
    up, written as glTF's v down), COLOR_0 (float32 linear RGBA), a material with
    ``factor`` and a PNG base colour texture with a sampler of ``wrap`` (wrapS, wrapT)."""
    blobs: list[bytes] = []
    views: list[dict[str, int]] = []
    accessors: list[dict[str, object]] = []

    def add(data: bytes) -> int:
        offset = sum(len(b) for b in blobs)
        blobs.append(data + b"\0" * (-len(data) % 4))
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(data)})
        return len(views) - 1

    def accessor(array: NDArray[np.generic], kind: str, component: int) -> int:
        view = add(np.ascontiguousarray(array).tobytes())
        entry: dict[str, object] = {
            "bufferView": view, "componentType": component, "count": int(array.shape[0]),
            "type": kind,
        }  # fmt: skip
        if kind == "VEC3" and component == 5126:
            entry["min"] = array.min(axis=0).tolist()
            entry["max"] = array.max(axis=0).tolist()
        accessors.append(entry)
        return len(accessors) - 1

    pos = accessor(np.asarray(positions, np.float32), "VEC3", 5126)
    idx = accessor(np.asarray(faces, np.uint32).reshape(-1), "SCALAR", 5125)
    attributes = {"POSITION": pos}
    if uv is not None:
        flipped = np.asarray(uv, np.float32).copy()
        flipped[:, 1] = 1.0 - flipped[:, 1]
        attributes["TEXCOORD_0"] = accessor(flipped, "VEC2", 5126)
    if colors is not None:
        attributes["COLOR_0"] = accessor(np.asarray(colors, np.float32), "VEC4", 5126)
    primitive: dict[str, object] = {"attributes": attributes, "indices": idx, "mode": 4}
    doc: dict[str, object] = {"asset": {"version": "2.0"}, "scene": 0}
    if factor is not None or image is not None:
        pbr: dict[str, object] = {"metallicFactor": 0.0}
        if factor is not None:
            pbr["baseColorFactor"] = list(factor)
        if image is not None:
            doc["images"] = [{"bufferView": add(image), "mimeType": "image/png"}]
            doc["samplers"] = [{"wrapS": wrap[0], "wrapT": wrap[1]}]
            doc["textures"] = [{"source": 0, "sampler": 0}]
            pbr["baseColorTexture"] = {"index": 0}
        doc["materials"] = [{"name": "surface", "pbrMetallicRoughness": pbr}]
        primitive["material"] = 0
    body = b"".join(blobs)
    doc.update(
        scenes=[{"nodes": [0]}], nodes=[{"mesh": 0}], meshes=[{"primitives": [primitive]}],
        accessors=accessors, bufferViews=views, buffers=[{"byteLength": len(body)}],
    )  # fmt: skip
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    chunks = struct.pack("<II", len(text), 0x4E4F534A) + text
    chunks += struct.pack("<II", len(body), 0x004E4942) + body
    return struct.pack("<4sII", b"glTF", 2, 12 + len(chunks)) + chunks


def zipped(entries: dict[str, bytes]) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
    return out.getvalue()
