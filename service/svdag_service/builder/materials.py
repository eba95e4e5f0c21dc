"""The colour data of a mesh, per triangle: material, UVs, vertex colours; and its textures.

What a colour build samples (``color_sample.cl``): the colour of a point of triangle ``t``
is, in linear RGB,

    materials[material[t]].factor x texture(uv at the point) x vertex colour at the point

(the texture's term is 1 without a texture, the vertex colours' 1 without them), then
encoded to 8-bit sRGB. The conventions, following glTF 2.0:

- **Factors** (glTF ``baseColorFactor``, MTL ``Kd``) are linear RGB, clamped to 0..1.
- **Textures** are 8-bit sRGB images: texels are decoded to linear before they are
  filtered (bilinearly) and multiplied.
- **Vertex colours**: glTF ``COLOR_0`` is linear (as the glTF specification says); PLY
  and OBJ colours are 8-bit sRGB (the display colours the tools write) and are decoded to
  linear. Both are interpolated in linear RGB. (trimesh gives glTF ``COLOR_0`` to 8 bits,
  so very dark glTF vertex colours are coarse.)
- **Alpha** is ignored everywhere (factor, texels, vertex colours): a voxel gets its
  colour whatever its opacity; ``alphaMode`` and ``alphaCutoff`` are not read.
- A triangle with no colour information at all gets :data:`DEFAULT_COLOR`, and the build
  says so in a warning.

May import: numpy, :mod:`svdag_opencl.constants` (the wrap modes) and
:mod:`svdag_service.builder.mesh_errors`, :mod:`svdag_service.builder.mesh_limits`.
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from svdag_opencl.constants import COLOR_WRAP_CLAMP, COLOR_WRAP_MIRROR, COLOR_WRAP_REPEAT

from svdag_service.builder.mesh_errors import MeshError, MeshTooLarge
from svdag_service.builder.mesh_limits import MeshLimits

__all__ = [
    "DEFAULT_COLOR",
    "WRAP_CLAMP",
    "WRAP_MIRROR",
    "WRAP_REPEAT",
    "Material",
    "MeshColors",
    "Texture",
    "TextureBudget",
    "linear_to_srgb8",
    "srgb8_to_linear",
    "srgb_start",
    "srgb_steps",
]

WRAP_REPEAT = COLOR_WRAP_REPEAT
WRAP_CLAMP = COLOR_WRAP_CLAMP
WRAP_MIRROR = COLOR_WRAP_MIRROR

DEFAULT_COLOR = (200, 200, 200)
"""The 8-bit sRGB colour of triangles that have no colour information."""

UV_LIMIT = float(1 << 20)
"""UVs are clamped to ``-UV_LIMIT .. UV_LIMIT`` (and NaN made 0) before sampling."""


def srgb8_to_linear(codes: NDArray[Any]) -> NDArray[np.float64]:
    """Linear values (float64, 0..1) of 8-bit sRGB codes (any shape, 0..255)."""
    s = np.asarray(codes, dtype=np.float64) / 255.0
    out: NDArray[np.float64] = np.where(s <= 0.04045, s / 12.92, ((s + 0.055) / 1.055) ** 2.4)
    return out


def srgb_steps() -> NDArray[np.float64]:
    """(255,) float64: the linear value at which 8-bit sRGB code ``c + 1`` begins, the
    decoded midpoint of codes ``c`` and ``c + 1`` (a value at a step goes up)."""
    return srgb8_to_linear(np.arange(255) + 0.5)


def srgb_start(bins: int) -> NDArray[np.uint8]:
    """(bins,) uint8: the 8-bit sRGB code of each linear value ``b / bins``
    (:func:`linear_to_srgb8`), where the kernel's encoding starts its search."""
    return linear_to_srgb8(np.arange(bins) / bins)


def linear_to_srgb8(linear: NDArray[Any]) -> NDArray[np.uint8]:
    """8-bit sRGB codes of linear values (any shape): the number of :func:`srgb_steps` at
    or below each value (below 0: 0; above 1: 255; NaN: 0)."""
    x = np.nan_to_num(np.asarray(linear, dtype=np.float64), nan=-1.0)
    out: NDArray[np.uint8] = np.searchsorted(srgb_steps(), x, side="right").astype(np.uint8)
    return out


def default_factor() -> tuple[float, float, float]:
    """:data:`DEFAULT_COLOR` as a linear factor."""
    r, g, b = (float(v) for v in srgb8_to_linear(np.array(DEFAULT_COLOR)))
    return r, g, b


@dataclass(frozen=True)
class Texture:
    """A texture image and its sampler.

    Attributes:
        pixels: (h, w, 4) uint8 RGBA, sRGB-encoded, row 0 the image's top (``v = 1``).
        wrap: the wrap modes along u and v (:data:`WRAP_REPEAT`, :data:`WRAP_CLAMP`,
            :data:`WRAP_MIRROR`).
        name: where it came from, for messages.
    """

    pixels: NDArray[np.uint8]
    wrap: tuple[int, int] = (WRAP_REPEAT, WRAP_REPEAT)
    name: str = ""


@dataclass(frozen=True)
class Material:
    """A material: a linear RGB factor (0..1 each) and a texture (an index into
    :attr:`MeshColors.textures`, ``-1`` for none)."""

    factor: tuple[float, float, float] = (1.0, 1.0, 1.0)
    texture: int = -1


@dataclass
class MeshColors:
    """The colour data of ``n`` triangles.

    Attributes:
        material: (n,) int32, each triangle's index into ``materials``.
        materials: the materials.
        textures: the textures the materials use.
        uv: (n, 3, 2) float32, each vertex's ``(u, v)`` (v up: OBJ's and OpenGL's
            convention; trimesh flips glTF's), or None when no triangle has a texture.
        rgb: (n, 3, 3) float32, each vertex's linear RGB colour, or None when no
            triangle has vertex colours (then 1).
        warnings: what the build should tell (no colour information, textures left out).
    """

    material: NDArray[np.int32]
    materials: list[Material]
    textures: list[Texture] = field(default_factory=list)
    uv: NDArray[np.float32] | None = None
    rgb: NDArray[np.float32] | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def count(self) -> int:
        return int(self.material.shape[0])


class TextureBudget:
    """The texture pixels a mesh may decode: each image at most
    ``limits.texture_pixels``, all of them together at most ``limits.total_texture_pixels``,
    checked on the image's declared size before it is decoded."""

    def __init__(self, limits: MeshLimits) -> None:
        self.limits = limits
        self.spent = 0

    def check(self, name: str, width: int, height: int, *, spend: bool = True) -> None:
        """Count a ``width`` x ``height`` image (or only check it: ``spend=False``); raise
        :class:`MeshTooLarge` over the limits."""
        pixels = int(width) * int(height)
        if pixels > self.limits.texture_pixels:
            raise MeshTooLarge(
                f"texture {name} has {width} x {height} = {pixels} pixels; at most "
                f"{self.limits.texture_pixels} are accepted"
            )
        if self.spent + pixels > self.limits.total_texture_pixels:
            raise MeshTooLarge(
                f"the mesh's textures have more than {self.limits.total_texture_pixels} "
                f"pixels in all (at {name})"
            )
        if spend:
            self.spent += pixels


def image_size(name: str, blob: bytes) -> tuple[int, int] | None:
    """The declared ``(width, height)`` of an image file's bytes (its header only), or
    None when it is no image PIL reads.

    Raises:
        MeshTooLarge: PIL refuses the image as a decompression bomb.
    """
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(blob)) as image:
                width, height = image.size
    except Image.DecompressionBombError as exc:
        raise MeshTooLarge(f"texture {name} is too large to decode: {exc}") from None
    except Exception:  # any unreadable image: the loader leaves it out too
        return None
    return int(width), int(height)


def decode_texture(name: str, image: Any, budget: TextureBudget) -> NDArray[np.uint8]:
    """(h, w, 4) uint8 RGBA of a PIL image that is not decoded yet, checked against the
    budget first.

    Raises:
        MeshTooLarge: over the budget.
        MeshError: the image cannot be decoded.
    """
    from PIL import Image

    width, height = image.size
    budget.check(name, width, height)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            rgba = np.asarray(image.convert("RGBA"), dtype=np.uint8)
    except MemoryError:
        raise
    except Exception as exc:
        raise MeshError(f"cannot decode texture {name}: {exc}") from None
    if rgba.ndim != 3 or rgba.shape[2] != 4 or rgba.size == 0:
        raise MeshError(f"texture {name} decodes to an empty or malformed image")
    return np.ascontiguousarray(rgba)


def clean_uv(uv: NDArray[Any]) -> NDArray[np.float32]:
    """UVs as float32, NaN made 0 and clamped to ``+-UV_LIMIT``."""
    out = np.nan_to_num(np.asarray(uv, dtype=np.float64), nan=0.0)
    return np.clip(out, -UV_LIMIT, UV_LIMIT).astype(np.float32)
