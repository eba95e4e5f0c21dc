"""Coloured scenes for the colour benchmarks, made with trimesh and PIL (nothing downloaded).

- :func:`textured_sphere`: a UV sphere with a detailed procedural image (GLB);
- :func:`box_room`: a Sponza-like box room, several materials: textured walls and floor,
  plain-coloured pillars and boxes (GLB);
- :func:`vertex_colored_scan`: the shared Stanford bunny with vertex colours (PLY).

Each returns ``(file bytes, file name)``, ready for ``build_mesh`` or ``POST /build``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import trimesh
from numpy.typing import NDArray
from PIL import Image

from paths import MESHES


def _noise(rng: np.random.Generator, size: int, octaves: int) -> NDArray[np.float64]:
    """(size, size) value noise in 0..1: octaves of bilinearly upscaled random grids."""
    out = np.zeros((size, size))
    for o in range(octaves):
        cells = 4 << o
        grid = rng.random((cells + 1, cells + 1))
        t = np.linspace(0, cells, size, endpoint=False)
        i = t.astype(int)
        f = t - i
        rows = grid[i] * (1 - f)[:, None] + grid[i + 1] * f[:, None]
        out += (rows[:, i] * (1 - f) + rows[:, i + 1] * f) / 2 ** (o + 1)
    return out


def detailed_image(size: int = 1024, seed: int = 1) -> Image.Image:
    """An RGB image with rings, stripes and noise at every scale (a stand-in for a
    photographic texture)."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:size, 0:size] / size
    rings = 0.5 + 0.5 * np.sin(40 * np.hypot(u - 0.3, v - 0.6))
    stripes = (np.floor(u * 24) + np.floor(v * 12)) % 2
    noise = _noise(rng, size, 6)
    r = 0.55 * rings + 0.45 * noise
    g = 0.35 * stripes + 0.65 * _noise(rng, size, 5)
    b = 0.5 * (1 - rings) * noise + 0.5 * v
    rgb = np.stack([r, g, b], axis=-1)
    return Image.fromarray(np.clip(rgb * 255, 0, 255).astype(np.uint8), "RGB")


def _glb(scene: trimesh.Scene | trimesh.Trimesh) -> bytes:
    data = trimesh.exchange.gltf.export_glb(
        scene if isinstance(scene, trimesh.Scene) else trimesh.Scene(scene)
    )
    return bytes(data)


def _textured(mesh: trimesh.Trimesh, uv: NDArray[np.float64], image: Image.Image) -> None:
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=image)
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, material=material)


def textured_sphere(subdivisions: int = 6, image_size: int = 1024) -> tuple[bytes, str]:
    """A sphere of radius 1 with spherical UVs on :func:`detailed_image`."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    p = sphere.vertices
    u = 0.5 + np.arctan2(p[:, 1], p[:, 0]) / (2 * np.pi)
    v = 0.5 + np.arcsin(np.clip(p[:, 2], -1, 1)) / np.pi
    _textured(sphere, np.stack([u, v], axis=1), detailed_image(image_size))
    return _glb(sphere), "textured_sphere.glb"


def _material_colour(mesh: trimesh.Trimesh, rgb: tuple[int, int, int]) -> None:
    """One colour from the material (glTF ``baseColorFactor``), no texture."""
    material = trimesh.visual.material.PBRMaterial(baseColorFactor=[*rgb, 255])
    mesh.visual = trimesh.visual.TextureVisuals(material=material)


def _box(
    extents: tuple[float, float, float], centre: tuple[float, float, float]
) -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=extents)
    box.apply_translation(centre)
    return box


def _planar_uv(mesh: trimesh.Trimesh, scale: float) -> NDArray[np.float64]:
    """UVs from the two coordinates each face spans most (per vertex, approximated by
    the larger extents of the mesh)."""
    axes = np.argsort(mesh.extents)[-2:]
    uv: NDArray[np.float64] = mesh.vertices[:, axes] * scale
    return uv


def box_room(image_size: int = 512) -> tuple[bytes, str]:
    """A 16 x 8 x 10 room: a textured floor and walls, a ceiling of one colour, eight
    pillars in two colours and a few textured crates."""
    scene = trimesh.Scene()
    rng = np.random.default_rng(3)
    floor = _box((16, 0.2, 10), (0, -0.1, 0))
    _textured(floor, _planar_uv(floor, 0.25), detailed_image(image_size, seed=2))
    scene.add_geometry(floor, geom_name="floor")
    brick = detailed_image(image_size, seed=4).transpose(Image.Transpose.ROTATE_90)
    for name, extents, centre in (
        ("wall_n", (16, 8, 0.2), (0, 4, -5)),
        ("wall_s", (16, 8, 0.2), (0, 4, 5)),
        ("wall_w", (0.2, 8, 10), (-8, 4, 0)),
        ("wall_e", (0.2, 8, 10), (8, 4, 0)),
    ):
        wall = _box(extents, centre)
        _textured(wall, _planar_uv(wall, 0.3), brick)
        scene.add_geometry(wall, geom_name=name)
    ceiling = _box((16, 0.2, 10), (0, 8.1, 0))
    _material_colour(ceiling, (230, 220, 200))
    scene.add_geometry(ceiling, geom_name="ceiling")
    for i, x in enumerate(np.linspace(-6, 6, 4)):
        for z in (-2.5, 2.5):
            pillar = trimesh.creation.cylinder(radius=0.5, height=8, sections=32)
            pillar.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
            pillar.apply_translation((x, 4, z))
            _material_colour(pillar, (180, 60, 50) if i % 2 else (60, 90, 170))
            scene.add_geometry(pillar, geom_name=f"pillar_{i}_{z}")
    for k in range(5):
        side = float(rng.uniform(0.6, 1.4))
        crate = _box(
            (side, side, side), (float(rng.uniform(-6, 6)), side / 2, float(rng.uniform(-4, 4)))
        )
        _textured(crate, _planar_uv(crate, 1.0), detailed_image(image_size // 2, seed=10 + k))
        scene.add_geometry(crate, geom_name=f"crate_{k}")
    return _glb(scene), "box_room.glb"


def vertex_colored_scan() -> tuple[bytes, str]:
    """The Stanford bunny with vertex colours: a smooth gradient of position with fine noise."""
    mesh = trimesh.load(MESHES / "stanford_bunny.obj", force="mesh")
    p = (mesh.vertices - mesh.bounds[0]) / mesh.extents.max()
    rng = np.random.default_rng(5)
    base = np.stack(
        [0.5 + 0.5 * np.sin(6 * p[:, 0]), 0.5 + 0.5 * np.cos(5 * p[:, 1]), p[:, 2]], axis=1
    )
    rgb = np.clip(base + rng.normal(0, 0.03, base.shape), 0, 1)
    colors = np.concatenate([rgb * 255, np.full((len(p), 1), 255)], axis=1).astype(np.uint8)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=colors)
    data = trimesh.exchange.ply.export_ply(mesh, encoding="binary", vertex_normal=False)
    return bytes(data), "bunny_colored.ply"


SCENES: dict[str, Callable[[], tuple[bytes, str]]] = {
    "textured_sphere": textured_sphere,
    "box_room": box_room,
    "vertex_colored_scan": vertex_colored_scan,
}
