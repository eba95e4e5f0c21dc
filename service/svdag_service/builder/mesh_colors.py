"""A mesh's colour data (:class:`~svdag_service.builder.materials.MeshColors`) gathered
from trimesh's geometries, one geometry instance at a time.

Per geometry, by its visual:

- ``TextureVisuals`` (glTF primitives with a material, OBJ faces with a ``usemtl``): the
  material's factor and texture (exact values from
  :mod:`~svdag_service.builder.material_sources` where the file gave them, else trimesh's
  8-bit ones), the UVs, and for glTF the raw ``COLOR_0`` (linear) if there is one.
- ``ColorVisuals`` of kind ``vertex`` or ``face`` (PLY colours, OBJ ``v x y z r g b``,
  glTF ``COLOR_0`` without a material): a white material and the colours (sRGB bytes,
  linear for glTF).
- Anything else: the default material (:data:`~svdag_service.builder.materials.DEFAULT_COLOR`),
  counted for the build's warning.

May import: numpy, :mod:`svdag_service.builder.materials`,
:mod:`svdag_service.builder.material_sources`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from svdag_service.builder.material_sources import MaterialSources, SourceMaterial
from svdag_service.builder.materials import (
    DEFAULT_COLOR,
    Material,
    MeshColors,
    Texture,
    TextureBudget,
    clean_uv,
    decode_texture,
    default_factor,
    srgb8_to_linear,
)

__all__ = ["ColorCollector"]


@dataclass
class _Piece:
    """One geometry instance's triangles: how many, and their attributes (or None)."""

    count: int
    material: NDArray[np.int32]
    uv: NDArray[np.float32] | None
    rgb: NDArray[np.float32] | None


class ColorCollector:
    """Gathers the colour data of a mesh's geometry instances, in order.

    Args:
        kind: the mesh type (``glb``, ``obj``, ...): glTF vertex colours are linear.
        sources: what the file said of its materials.
        budget: the texture limits (images are decoded here, once each).
    """

    def __init__(self, kind: str, sources: MaterialSources, budget: TextureBudget) -> None:
        self.linear_vertex_colors = kind in ("glb", "gltf")
        self.sources = sources
        self.budget = budget
        self.materials: list[Material] = [Material(default_factor()), Material()]
        self.textures: list[Texture] = []
        self.warnings: list[str] = []
        self.default_triangles = 0
        self._pieces: list[_Piece] = []
        self._by_material: dict[int, tuple[int, bool]] = {}
        self._by_image: dict[tuple[int, tuple[int, int]], int] = {}
        self._keep: list[Any] = []  # the trimesh objects whose ids key the caches

    _DEFAULT, _WHITE = 0, 1

    def add(self, geometry: Any, faces: NDArray[np.int64]) -> None:
        """Add a geometry instance's triangles: ``faces`` (k, 3), its vertex indices, in
        the order its triangles were taken (after the instance's transform)."""
        from trimesh.visual import ColorVisuals, TextureVisuals

        visual = getattr(geometry, "visual", None)
        count = int(faces.shape[0])
        n_vertices = len(geometry.vertices)
        if isinstance(visual, TextureVisuals) and not _stand_in(visual.material):
            piece = self._textured(visual, faces, n_vertices)
        elif isinstance(visual, ColorVisuals) and visual.kind in ("vertex", "face"):
            piece = self._colored(visual, faces)
        else:
            piece = _Piece(count, np.full(count, self._DEFAULT, np.int32), None, None)
            self.default_triangles += count
        self._pieces.append(piece)

    def finish(self) -> MeshColors:
        """The colour data of every triangle added, in order."""
        total = sum(p.count for p in self._pieces)
        material = np.concatenate([p.material for p in self._pieces] or [np.zeros(0, np.int32)])
        uv = _stack([p.uv for p in self._pieces], [p.count for p in self._pieces], (3, 2), 0.0)
        rgb = _stack([p.rgb for p in self._pieces], [p.count for p in self._pieces], (3, 3), 1.0)
        self._pieces = []
        warnings = list(dict.fromkeys(self.warnings))
        if self.default_triangles:
            what = (
                "the mesh has no colour information"
                if self.default_triangles == total
                else f"{self.default_triangles} of {total} triangles have no colour information"
            )
            warnings.append(f"{what}: the default colour {DEFAULT_COLOR} (sRGB) is used")
        return MeshColors(
            material=material.astype(np.int32),
            materials=self.materials,
            textures=self.textures,
            uv=uv,
            rgb=rgb,
            warnings=warnings,
        )

    # ------------------------------------------------------------------ visuals

    def _textured(self, visual: Any, faces: NDArray[np.int64], n_vertices: int) -> _Piece:
        count = int(faces.shape[0])
        index, textured = self._material(visual.material)
        uv = None
        if textured:
            raw = visual.uv
            if raw is not None and np.asarray(raw).shape == (n_vertices, 2):
                uv = clean_uv(np.asarray(raw)[faces])
            else:
                source = self.sources.materials.get(str(getattr(visual.material, "name", "")))
                self.warnings.append(
                    f"material {_name(visual.material, source)} has a texture but its triangles no "
                    "UVs: its factor alone is used"
                )
                index = self._untextured(index)
        rgb = None
        raw_colors = visual.vertex_attributes.get("color") if self.linear_vertex_colors else None
        if raw_colors is not None:
            rgb = _linear_colors(np.asarray(raw_colors), n_vertices)
            rgb = None if rgb is None else rgb[faces]
        return _Piece(count, np.full(count, index, np.int32), uv, rgb)

    def _colored(self, visual: Any, faces: NDArray[np.int64]) -> _Piece:
        count = int(faces.shape[0])
        if visual.kind == "face":
            codes = np.asarray(visual.face_colors)[:, :3]
            per_face = self._decode(codes)
            rgb = np.repeat(per_face[:, None, :], 3, axis=1)
        else:
            codes = np.asarray(visual.vertex_colors)[:, :3]
            rgb = self._decode(codes)[faces]
        return _Piece(count, np.full(count, self._WHITE, np.int32), None, rgb)

    def _decode(self, codes: NDArray[Any]) -> NDArray[np.float32]:
        """Linear RGB float32 of 8-bit colours: glTF's are linear already, others sRGB."""
        if self.linear_vertex_colors:
            return (np.asarray(codes, dtype=np.float64) / 255.0).astype(np.float32)
        return srgb8_to_linear(codes).astype(np.float32)

    # ------------------------------------------------------------------ materials

    def _material(self, material: Any) -> tuple[int, bool]:
        """The index of a trimesh material among :attr:`materials`, and whether it has a
        texture (cached by the object)."""
        known = self._by_material.get(id(material))
        if known is not None:
            return known
        source = self.sources.materials.get(str(getattr(material, "name", "") or ""))
        if source is not None:
            self.warnings.extend(source.notes)
        factor = source.factor if source is not None and source.factor is not None else None
        if factor is None:
            factor = _trimesh_factor(material)
        image = _trimesh_image(material)
        texture = -1
        if image is not None:
            texture = self._texture(image, source, _name(material, source))
        elif source is not None and source.texture is not None:
            self.warnings.append(
                f"material {_name(material, source)}: its texture ({source.texture}) could not be "
                "read; its factor alone is used"
            )
        self.materials.append(Material(factor, texture))
        self._keep.append(material)
        result = (len(self.materials) - 1, texture >= 0)
        self._by_material[id(material)] = result
        return result

    def _untextured(self, index: int) -> int:
        self.materials.append(Material(self.materials[index].factor, -1))
        return len(self.materials) - 1

    def _texture(self, image: Any, source: SourceMaterial | None, name: str) -> int:
        wrap = source.wrap if source is not None else (0, 0)
        key = (id(image), wrap)
        known = self._by_image.get(key)
        if known is not None:
            return known
        where = source.texture if source is not None and source.texture else f"of material {name}"
        pixels = decode_texture(str(where), image, self.budget)
        self.textures.append(Texture(pixels, wrap, str(where)))
        self._keep.append(image)
        self._by_image[key] = len(self.textures) - 1
        return len(self.textures) - 1


def _stand_in(material: Any) -> bool:
    """Whether a material is none, or the one trimesh makes up for UVs without a material
    (a ``SimpleMaterial`` with no name of its own and a grey 2 x 2 image)."""
    from trimesh.visual.material import SimpleMaterial

    if material is None:
        return True
    return isinstance(material, SimpleMaterial) and getattr(material, "_name", None) is None


def _name(material: Any, source: SourceMaterial | None = None) -> str:
    """How messages name a material: its file's label, else trimesh's name, quoted."""
    if source is not None and source.label is not None:
        return source.label
    return repr(str(getattr(material, "name", "") or "(unnamed)"))


def _trimesh_factor(material: Any) -> tuple[float, float, float]:
    """A trimesh material's colour as a linear factor (its 8 bits over 255)."""
    value = getattr(material, "baseColorFactor", None)
    if value is None:
        value = getattr(material, "diffuse", None)
    if value is None:
        return (1.0, 1.0, 1.0)
    rgb = np.asarray(value, dtype=np.float64).reshape(-1)[:3] / 255.0
    r, g, b = (float(v) for v in np.clip(rgb, 0.0, 1.0))
    return r, g, b


def _trimesh_image(material: Any) -> Any:
    """A trimesh material's base colour image (PBR) or image (simple), or None."""
    image = getattr(material, "baseColorTexture", None)
    if image is None:
        image = getattr(material, "image", None)
    return image if hasattr(image, "size") and hasattr(image, "convert") else None


def _linear_colors(raw: NDArray[Any], n_vertices: int) -> NDArray[np.float32] | None:
    """glTF ``COLOR_0`` as trimesh read it (floats, or normalized unsigned bytes or
    shorts; RGB or RGBA) to linear RGB float32; None if it does not fit the vertices."""
    if raw.ndim != 2 or raw.shape[0] != n_vertices or raw.shape[1] not in (3, 4):
        return None
    values = raw[:, :3]
    if np.issubdtype(values.dtype, np.floating):
        out = np.nan_to_num(values.astype(np.float64), nan=0.0)
    elif values.dtype == np.uint8:
        out = values / 255.0
    elif values.dtype == np.uint16:
        out = values / 65535.0
    else:
        return None
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def _stack(
    parts: list[NDArray[np.float32] | None], counts: list[int], shape: tuple[int, int], fill: float
) -> NDArray[np.float32] | None:
    """The pieces' arrays end to end, ``fill`` where a piece has none; None if none has."""
    if all(p is None for p in parts):
        return None
    out = np.full((sum(counts), *shape), fill, dtype=np.float32)
    at = 0
    for part, count in zip(parts, counts, strict=True):
        if part is not None:
            out[at : at + count] = part
        at += count
    return out
