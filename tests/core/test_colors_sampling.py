"""Colour builds: each set voxel's colour against the independent float64 sampler of the
rule (tests/core/color_reference.py), on known scenes, and the depth-first order."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from numpy.typing import NDArray
from svdag_opencl.device import Device

from svdag import DAG
from svdag import colors as svcc
from svdag import format as svdag_format
from svdag.cli import main
from svdag.voxel_order import depth_first_index, depth_first_key
from svdag_service.builder import morton
from svdag_service.builder.color_sample import ColorSampler
from svdag_service.builder.materials import DEFAULT_COLOR, Material, MeshColors
from svdag_service.builder.mesh import load_mesh, load_triangles
from svdag_service.builder.mesh_errors import MeshTooLarge
from svdag_service.builder.mesh_limits import MeshLimits
from svdag_service.builder.pipeline import BuildOptions, BuildResult, build_mesh, grid_for
from svdag_service.builder.voxelize import BrickVoxelizer, to_grid, voxelize_grid_colored
from tests.paths import MESHES

from .color_reference import CLAMP, MIRROR, REPEAT, Scene, interior, reference_colors, srgb_decode
from .colored_scenes import (
    GL_CLAMP,
    GL_MIRROR,
    GL_REPEAT,
    glb,
    png,
    quadrants,
    uv_sphere,
    zipped,
)

BOUNDS = (-1.0, -1.0, -1.0, 2.0)
QUADRANT_COLOURS = [(220, 30, 40), (30, 200, 60), (40, 60, 230), (240, 220, 20)]
GL_TO_WRAP = {GL_REPEAT: REPEAT, GL_CLAMP: CLAMP, GL_MIRROR: MIRROR}


def _build(data: bytes, file_type: str, depth: int, **options: Any) -> tuple[BuildResult, DAG]:
    result = build_mesh(
        data,
        BuildOptions(depth=depth, bounds=BOUNDS, colors=True, **options),
        file_type=file_type,
        keep_voxel_colors=True,
    )
    return result, DAG(result.data)


def _voxels(dag: DAG) -> NDArray[np.int64]:
    """The DAG's set voxels in depth-first order (sorted by svdag.voxel_order's key)."""
    voxels = np.concatenate(list(dag.iter_voxels()))
    return voxels[np.argsort(depth_first_key(voxels, dag.depth), kind="stable")]


def _grid(points: NDArray[np.float64], depth: int) -> NDArray[np.float64]:
    origin = np.asarray(BOUNDS[:3])
    return to_grid(np.asarray(points, dtype=np.float64), origin, BOUNDS[3] / (1 << depth))


def _face_coloured_cube() -> tuple[bytes, NDArray[np.uint8]]:
    """A box (off the voxel planes) with one colour per face, as PLY face colours."""
    mesh = trimesh.creation.box(extents=(1.1, 0.9, 1.3))
    mesh.apply_translation((0.013, -0.021, 0.007))
    palette = np.array(
        [
            [230, 20, 20],
            [20, 230, 20],
            [20, 20, 230],
            [230, 230, 20],
            [20, 230, 230],
            [230, 20, 230],
        ]
    )
    axis = np.argmax(np.abs(mesh.face_normals), axis=1)
    side = (mesh.face_normals[np.arange(len(axis)), axis] > 0).astype(int)
    colours = np.concatenate([palette[2 * axis + side], np.full((len(axis), 1), 255)], axis=1)
    mesh.visual.face_colors = colours.astype(np.uint8)
    return mesh.export(file_type="ply"), colours[:, :3].astype(np.uint8)


def test_cube_with_one_colour_per_face() -> None:
    data, face_colours = _face_coloured_cube()
    depth = 6
    result, dag = _build(data, "ply", depth)
    voxels = _voxels(dag)
    got = result.voxel_colors
    assert got is not None
    tri = _grid(load_triangles(data, "ply"), depth)
    expected = reference_colors(Scene(tri, srgb_decode(face_colours)), voxels)
    inner = interior(voxels, expected, depth)
    assert inner.mean() > 0.5
    np.testing.assert_array_equal(got[inner], expected[inner])
    assert {tuple(c) for c in got[inner].tolist()} == {tuple(c) for c in face_colours.tolist()}
    assert np.mean(np.any(got != expected, axis=1)) < 0.005
    assert result.stats["warnings"] == []


def _quadrant_sphere(depth: int = 7, **kwargs: Any) -> tuple[bytes, Scene, NDArray[np.uint8]]:
    """A UV sphere with a four-quadrant texture (GLB, embedded PNG) and its reference scene
    (grid coordinates at ``depth``)."""
    vertices, faces, uv = uv_sphere((0.02, -0.01, 0.03), 0.8)
    pixels = quadrants(64, QUADRANT_COLOURS)
    wrap = kwargs.pop("wrap", (GL_REPEAT, GL_CLAMP))
    data = glb(vertices, faces, uv=uv, image=png(pixels), wrap=wrap, **kwargs)
    stored = vertices.astype(np.float32).astype(np.float64)  # as the GLB holds them
    scene = Scene(
        tri=_grid(stored[faces], depth),
        factor=np.ones((len(faces), 3)),
        uv=uv.astype(np.float32).astype(np.float64)[faces],
        texture=np.zeros(len(faces), dtype=np.int64),
        textures=((pixels, (GL_TO_WRAP[wrap[0]], GL_TO_WRAP[wrap[1]])),),
    )
    return data, scene, pixels


def test_sphere_with_a_quadrant_texture() -> None:
    data, scene, _ = _quadrant_sphere()
    result, dag = _build(data, "glb", 7)
    voxels = _voxels(dag)
    expected = reference_colors(scene, voxels)
    inner = interior(voxels, expected, 7)
    assert inner.mean() > 0.5
    got = result.voxel_colors
    assert got is not None
    np.testing.assert_array_equal(got[inner], expected[inner])
    assert {tuple(c) for c in got[inner].tolist()} == set(QUADRANT_COLOURS)
    diff = np.abs(got.astype(int) - expected.astype(int)).max(axis=1)
    assert np.mean(diff > 1) < 0.01


@pytest.mark.parametrize(
    "wrap", [(GL_REPEAT, GL_MIRROR), (GL_CLAMP, GL_REPEAT), (GL_MIRROR, GL_CLAMP)]
)
def test_wrap_modes_and_bilinear_filtering(wrap: tuple[int, int]) -> None:
    """A square in a plane with UVs far outside 0..1 over a 3 x 2 texture: every voxel is
    sampled (bilinear between texel centres, the sampler's wrap along each axis)."""
    corners = np.array(
        [[-0.9, -0.9, 0.0137], [0.9, -0.9, 0.0137], [0.9, 0.9, 0.0137], [-0.9, 0.9, 0.0137]]
    )
    uv = np.array([[-1.3, -0.7], [2.6, -0.7], [2.6, 1.9], [-1.3, 1.9]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    pixels = np.zeros((2, 3, 4), dtype=np.uint8)
    pixels[..., :3] = [
        [[250, 10, 10], [10, 250, 10], [10, 10, 250]],
        [[250, 250, 10], [10, 250, 250], [130, 60, 200]],
    ]
    pixels[..., 3] = 255
    data = glb(corners, faces, uv=uv, image=png(pixels), wrap=wrap)
    depth = 6
    result, dag = _build(data, "glb", depth)
    voxels = _voxels(dag)
    scene = Scene(
        tri=_grid(corners.astype(np.float32).astype(np.float64)[faces], depth),
        factor=np.ones((2, 3)),
        uv=uv.astype(np.float32).astype(np.float64)[faces],
        texture=np.zeros(2, dtype=np.int64),
        textures=((pixels, (GL_TO_WRAP[wrap[0]], GL_TO_WRAP[wrap[1]])),),
    )
    expected = reference_colors(scene, voxels)
    got = result.voxel_colors
    assert got is not None
    assert len(np.unique(expected, axis=0)) > 100  # the filtering shows
    assert np.abs(got.astype(int) - expected.astype(int)).max() <= 1
    assert np.mean(np.any(got != expected, axis=1)) < 0.001


def _position_colours(points: NDArray[np.float64]) -> NDArray[np.uint8]:
    """8-bit colours that vary with position across the grid."""
    return np.clip(np.round((points + 1.0) * 127.5), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("file_type", ["ply", "obj"])
def test_vertex_colours_by_position(file_type: str) -> None:
    """PLY vertex colours and OBJ ``v x y z r g b``: sRGB bytes, interpolated in linear."""
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.85)
    mesh.apply_translation((0.011, 0.017, -0.013))
    codes = _position_colours(mesh.vertices)
    mesh.visual.vertex_colors = np.concatenate([codes, np.full((len(codes), 1), 255)], axis=1)
    exported = mesh.export(file_type=file_type)
    data = exported.encode() if isinstance(exported, str) else exported
    depth = 6
    result, dag = _build(data, file_type, depth)
    voxels = _voxels(dag)
    loaded = load_triangles(data, file_type)
    scene = Scene(
        tri=_grid(loaded, depth),
        factor=np.ones((len(loaded), 3)),
        rgb=srgb_decode(_loaded_vertex_codes(data, file_type)),
    )
    expected = reference_colors(scene, voxels)
    got = result.voxel_colors
    assert got is not None
    diff = np.abs(got.astype(int) - expected.astype(int))
    assert diff.max() <= 2
    assert np.mean(diff.max(axis=1) == 0) > 0.95


def _loaded_vertex_codes(data: bytes, file_type: str) -> NDArray[np.float64]:
    """(n, 3, 3) the 8-bit vertex colours of each triangle's vertices, as stored in the file."""
    mesh: Any = trimesh.load(
        trimesh.util.wrap_as_stream(data), file_type=file_type, force="mesh", process=False
    )
    codes: NDArray[np.uint8] = np.asarray(mesh.visual.vertex_colors)[:, :3]
    out: NDArray[np.float64] = codes[np.asarray(mesh.faces)].astype(np.float64)
    return out


def test_factor_times_texture_times_vertex_colour() -> None:
    """glTF: baseColorFactor x the texture x COLOR_0 (linear), multiplied in linear RGB."""
    vertices, faces, _ = uv_sphere((0.02, -0.01, 0.03), 0.8)
    linear = np.clip((vertices + 1.0) / 2.0, 0.0, 1.0).astype(np.float32)
    rgba = np.concatenate([linear, np.ones((len(linear), 1), np.float32)], axis=1)
    factor = (0.5, 0.8, 1.0, 1.0)
    depth = 6
    data, scene, _ = _quadrant_sphere(depth, colors=rgba, factor=factor)
    result, dag = _build(data, "glb", depth)
    voxels = _voxels(dag)
    plain = reference_colors(scene, voxels)  # the texture alone, for its edges
    # trimesh reads COLOR_0 to 8 bits (materials.py says so): the reference does too.
    codes = np.round(linear.astype(np.float64) * 255.0) / 255.0
    scene.rgb = codes[faces]
    scene.factor = np.tile(factor[:3], (len(faces), 1))
    expected = reference_colors(scene, voxels)
    inner = interior(voxels, plain, depth)
    got = result.voxel_colors
    assert got is not None
    assert inner.mean() > 0.4
    assert np.abs(got[inner].astype(int) - expected[inner].astype(int)).max() <= 2


def test_mesh_without_colours_gets_the_default() -> None:
    result = build_mesh(
        MESHES / "suzanne.obj", BuildOptions(depth=6, colors=True), keep_voxel_colors=True
    )
    assert result.voxel_colors is not None
    assert np.all(result.voxel_colors == DEFAULT_COLOR)
    assert result.stats["warnings"] == [
        "the mesh has no colour information: the default colour (200, 200, 200) (sRGB) is used"
    ]
    assert result.stats["colors"]["count"] == result.stats["voxels"]


def test_colours_are_in_depth_first_order_and_independent_of_bricks(device: Device) -> None:
    data, _, _ = _quadrant_sphere()
    loaded = load_mesh(data, "glb", colors=True)
    assert loaded.colors is not None
    depth = 7
    tri = _grid(loaded.triangles, depth)
    samplers: list[ColorSampler] = []
    pieces = list(voxelize_grid_colored(device, tri, loaded.colors, depth, 4, sampler=samplers))
    assert len(pieces) > 8  # many bricks
    assert samplers[0].fallback_voxels == 0
    emitted = np.concatenate([_leaf_voxels(codes, masks) for _, codes, masks, _ in pieces])
    colours = np.concatenate([rgb for *_, rgb in pieces])
    result, dag = _build(data, "glb", depth)
    np.testing.assert_array_equal(depth_first_index(dag.nodes, emitted), np.arange(len(emitted)))
    np.testing.assert_array_equal(colours, result.voxel_colors)
    np.testing.assert_array_equal(dag.colors(emitted), colours)


def _leaf_voxels(codes: NDArray[np.uint64], masks: NDArray[np.uint64]) -> NDArray[np.int64]:
    """The voxels of leaves (global codes, masks) in the order the colours come: leaf by
    leaf, within a leaf by increasing bit x + 4 y + 16 z."""
    bits = ((masks[:, None] >> np.arange(64, dtype=np.uint64)) & np.uint64(1)).astype(bool)
    leaf, bit = np.nonzero(bits)
    local = np.stack([bit & 3, (bit >> 2) & 3, bit >> 4], axis=1)
    return morton.decode(codes[leaf]) * 4 + local


def test_fallback_search_colours_like_the_walk(device: Device) -> None:
    """The fallback (for set voxels the walk did not visit: none expected) finds the same
    triangle and colour as the walk."""
    data, _, _ = _quadrant_sphere()
    loaded = load_mesh(data, "glb", colors=True)
    assert loaded.colors is not None
    tri = _grid(loaded.triangles, 7)
    vox = BrickVoxelizer(device, 7)
    sampler = ColorSampler(device, loaded.colors)
    codes, masks, rgb = vox.voxelize_colored(tri, (0, 0, 0), sampler, np.arange(len(tri)))
    voxels = _leaf_voxels(codes, masks)
    pick = np.arange(0, len(voxels), 97)
    prepared = vox.prepare(tri, (0, 0, 0))
    assert prepared is not None
    tris, kept = prepared
    again = sampler.listed_colors(tris, kept, voxels[pick])
    np.testing.assert_array_equal(again, rgb[pick])
    assert sampler.fallback_voxels == len(pick)


def test_lossy_colours_stay_within_the_bound() -> None:
    data, _, _ = _quadrant_sphere()
    exact, _ = _build(data, "glb", 7)
    lossy, dag = _build(data, "glb", 7, color_error=8)
    assert exact.voxel_colors is not None
    assert lossy.colors is not None
    np.testing.assert_array_equal(lossy.voxel_colors, exact.voxel_colors)  # sampled alike
    stored = svcc.decode(lossy.colors)
    assert np.abs(stored.astype(int) - exact.voxel_colors.astype(int)).max() <= 8
    stats = lossy.stats["colors"]
    assert stats["max_error"] == 8
    assert stats["bytes"] == len(lossy.colors)
    assert stats["count"] == len(stored) == dag.voxels


def test_lossless_stream_round_trips() -> None:
    data, _ = _face_coloured_cube()
    result, dag = _build(data, "ply", 6)
    assert dag.has_colors
    assert result.colors is not None
    np.testing.assert_array_equal(svcc.decode(result.colors), result.voxel_colors)


def test_geometry_of_a_colour_build_is_the_plain_build() -> None:
    data, _, _ = _quadrant_sphere()
    coloured, _ = _build(data, "glb", 7)
    plain = build_mesh(data, BuildOptions(depth=7, bounds=BOUNDS), file_type="glb")
    a, b = svdag_format.decode(coloured.data), svdag_format.decode(plain.data)
    assert a.colors is not None
    assert b.colors is None
    assert a.words.tobytes() == b.words.tobytes()
    assert "colors" not in plain.stats
    assert "warnings" not in plain.stats


# Builds without colours are byte-identical to those before colours existed (sha256 of
# the files at commit 792612d).
UNCOLOURED = {
    ("stanford_bunny.obj", 9): "90391bf8265ca65ef28a471c6ed91028ef88936f49d9f21cd93754445404495e",
    ("sponza_decimated.obj", 8): "3950c8facc23e22dd48cb66f62e591c3b11370ae6287220f10f810ee4842b8d4",
}


@pytest.mark.parametrize(("name", "depth"), sorted(UNCOLOURED))
def test_builds_without_colours_are_unchanged(name: str, depth: int) -> None:
    data = build_mesh(MESHES / name, BuildOptions(depth=depth)).data
    assert hashlib.sha256(data).hexdigest() == UNCOLOURED[name, depth]


@pytest.mark.parametrize("name", sorted(p.name for p in MESHES.glob("*.*") if p.suffix != ".txt"))
def test_colour_loading_reads_the_same_triangles(name: str) -> None:
    loaded = load_mesh(MESHES / name, colors=True)
    np.testing.assert_array_equal(loaded.triangles, load_triangles(MESHES / name))
    assert loaded.colors is not None
    assert loaded.colors.count == len(loaded.triangles)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"colors": True, "color_error": 256}, "color error must be an integer in 0..255"),
        ({"colors": True, "color_error": -1}, "color error must be an integer in 0..255"),
        ({"colors": True, "color_error": True}, "color error must be an integer in 0..255"),
        ({"colors": True, "color_error": 2.0}, "color error must be an integer in 0..255"),
        ({"color_error": 4}, "a color error needs colors"),
        ({"colors": 1}, "colors must be true or false"),
    ],
)
def test_colour_options_are_checked(options: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        BuildOptions(**options).validate()


def test_triangles_alone_build_with_the_default_colour() -> None:
    from svdag_service.builder.pipeline import build_triangles

    tri = load_triangles(MESHES / "suzanne.obj")
    result = build_triangles(tri, BuildOptions(depth=5, colors=True), keep_voxel_colors=True)
    assert result.voxel_colors is not None
    assert np.all(result.voxel_colors == DEFAULT_COLOR)
    assert result.stats["warnings"]
    colors = MeshColors(np.zeros(len(tri), np.int32), [Material((1.0, 0.0, 0.0))])
    red = build_triangles(
        tri, BuildOptions(depth=5, colors=True), colors=colors, keep_voxel_colors=True
    )
    assert red.voxel_colors is not None
    assert np.all(red.voxel_colors == (255, 0, 0))


def test_mtllib_lines_found_as_line_by_line() -> None:
    """The OBJ's MTL names: the rest of each line whose first word is ``mtllib`` (found
    without splitting every vertex and face line), for every kind of line end."""
    from svdag_service.builder.material_sources import _arguments

    text = (
        "mtllib a.mtl\nv 1 2 3\n  mtllib   b c.mtl  \r\nxmtllib q\nmtllib\nmtllib\tx\x0b"
        "mtllib y\rmtllib z\r\nfoo mtllib bar\n\u2028mtllib u\nv mtllib\nmtllib last\n"
    ).encode() + b"\xff mtllib w\n"
    assert _arguments(text, "mtllib") == ["a.mtl", "b c.mtl", "x", "y", "z", "u", "last"]
    assert _arguments(b"v 1 2 3\n" * 1000, "mtllib") == []


def test_cli_builds_a_zip_with_colours(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``svdag build model.zip --colors --color-error E``: a version 2 file, the colour
    statistics, the archive's warnings on stderr and in the statistics."""
    vertices, faces, uv = uv_sphere((0.0, 0.0, 0.0), 0.8, 24, 12)
    lines = [f"v {x} {y} {z}" for x, y, z in vertices] + [f"vt {u} {v}" for u, v in uv]
    lines += ["mtllib model.mtl", "usemtl skin"]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in faces]
    mtl = b"newmtl skin\nKd 1 1 1\nmap_Kd skin.png\nmap_Ks missing.png\n"
    archive = zipped(
        {
            "model.obj": "\n".join(lines).encode(),
            "model.mtl": mtl,
            "skin.png": png(quadrants(16, QUADRANT_COLOURS)),
        }
    )
    source = tmp_path / "model.zip"
    source.write_bytes(archive)
    out, stats_path = tmp_path / "model.svdag", tmp_path / "stats.json"
    args = ["build", str(source), "-d", "6", "--colors", "--color-error", "4"]
    assert main([*args, "-o", str(out), "--stats", str(stats_path)]) == 0
    stats = json.loads(stats_path.read_text())
    warning = "the MTL refers to 'missing.png', which is not in the archive"
    assert stats["warnings"] == [warning]
    assert warning in capsys.readouterr().err
    assert stats["colors"]["max_error"] == 4
    dag = DAG.load(out)
    assert dag.version == 2
    assert dag.has_colors
    assert stats["colors"]["count"] == dag.voxels
    stored = dag.colors(_voxels(dag))
    near = [np.abs(stored.astype(int) - c).max(axis=1) <= 4 for c in QUADRANT_COLOURS]
    assert np.mean(np.any(near, axis=0)) > 0.5  # mostly the texture's colours


def test_cli_refuses_a_colour_error_without_colours(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["build", str(MESHES / "suzanne.obj"), "-o", str(tmp_path / "x.svdag")]
    assert main([*args, "--color-error", "3"]) == 2
    assert "a color error needs colors" in capsys.readouterr().err
    assert main([*args, "--colors", "--color-error", "300"]) == 2
    assert not (tmp_path / "x.svdag").exists()


def test_one_plain_material_skips_the_kernels_with_the_same_colours(device: Device) -> None:
    """A brick whose triangles share one material without texture or vertex colours is
    coloured without the kernels; the kernels give the same colours (two equal materials)."""
    triangles = load_triangles(MESHES / "suzanne.obj")
    grid = grid_for(triangles, 6)
    tri = to_grid(triangles, np.asarray(grid.origin), grid.voxel_size)
    factor = (0.3, 0.55, 0.021)
    one = MeshColors(np.zeros(len(tri), np.int32), [Material(factor)])
    two = MeshColors((np.arange(len(tri)) % 2).astype(np.int32), [Material(factor)] * 2)
    runs = []
    for colors in (one, two):
        samplers: list[ColorSampler] = []
        pieces = list(voxelize_grid_colored(device, tri, colors, 6, 4, sampler=samplers))
        runs.append((np.concatenate([rgb for *_, rgb in pieces]), samplers[0]))
    (fast, skipped), (slow, walked) = runs
    assert skipped.constant_bricks == len(pieces) > 8
    assert walked.constant_bricks < len(pieces) / 4  # bricks of one triangle, or of even ones
    np.testing.assert_array_equal(fast, slow)
    assert len(np.unique(slow, axis=0)) == 1


def test_gltf_texture_problems() -> None:
    """An unreadable texture is a warning naming the file's material (its factor colours);
    one over the pixel limit is refused on its declared size."""
    vertices, faces, uv = uv_sphere((0.0, 0.0, 0.0), 0.8, 12, 6)
    broken = glb(vertices, faces, uv=uv, image=b"not an image", factor=(0.5, 0.5, 0.5, 1.0))
    loaded = load_mesh(broken, "glb", colors=True)
    assert loaded.warnings == [
        "material 0 ('surface'): its texture (image 0) could not be read; its factor alone is used"
    ]
    assert loaded.colors is not None
    assert loaded.colors.materials[int(loaded.colors.material[0])] == Material((0.5, 0.5, 0.5))
    big = glb(vertices, faces, uv=uv, image=png(quadrants(64, QUADRANT_COLOURS)))
    with pytest.raises(MeshTooLarge, match="texture image 0 has 64 x 64 = 4096 pixels"):
        load_mesh(big, "glb", colors=True, limits=MeshLimits(texture_pixels=4000))
