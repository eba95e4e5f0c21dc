"""Reading OBJ + MTL + texture uploads from a .zip (svdag_service.builder.archive)."""

from __future__ import annotations

import io
import logging
import stat
import struct
import time
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from PIL import Image

from svdag_service.builder import archive as archive_module
from svdag_service.builder.archive import Archive, ArchiveLimits, read_archive
from svdag_service.builder.materials import WRAP_CLAMP, Material
from svdag_service.builder.mesh import detect_type, load_mesh, load_triangles
from svdag_service.builder.mesh_errors import MeshError, MeshTooLarge
from svdag_service.builder.mesh_limits import MeshLimits
from svdag_service.settings import Settings

OBJ = b"""mtllib model.mtl
v 0 0 0
v 1 0 0
v 0 1 0
vt 0 0
vt 1 0
vt 0 1
usemtl wood
f 1/1 2/2 3/3
"""
MTL = b"""newmtl wood
Kd 1 1 1
map_Kd textures/wood.png
"""


def _png() -> bytes:
    pixels = np.zeros((8, 8, 3), dtype=np.uint8)
    pixels[:4, :, 0] = 255
    pixels[4:, :, 2] = 200
    out = io.BytesIO()
    Image.fromarray(pixels).save(out, format="PNG")
    return out.getvalue()


def _zip(entries: dict[str, bytes]) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
    return out.getvalue()


def _good() -> dict[str, bytes]:
    return {"model/model.obj": OBJ, "model/model.mtl": MTL, "model/textures/wood.png": _png()}


def _load(archive: Archive) -> trimesh.Trimesh:
    logging.getLogger("trimesh").setLevel(logging.ERROR)
    resolver: Any = archive.resolver()  # a trimesh resolver by its methods
    mesh = trimesh.load(
        io.BytesIO(archive.obj),
        file_type="obj",
        resolver=resolver,
        force="mesh",
        process=False,
    )
    assert isinstance(mesh, trimesh.Trimesh)
    return mesh


def test_good_archive_loads_textured() -> None:
    archive = read_archive(_zip(_good()))
    assert archive.obj_name == "model/model.obj"
    assert sorted(archive.files) == sorted(_good())
    assert archive.warnings == []
    mesh = _load(archive)
    assert len(mesh.faces) == 1
    visual = mesh.visual
    assert isinstance(visual, trimesh.visual.TextureVisuals)
    image: Any = visual.material.image
    assert image is not None
    assert image.size == (8, 8)


def test_resolver_serves_only_the_archive() -> None:
    resolver = read_archive(_zip(_good())).resolver()
    assert resolver.get("model.mtl") == MTL
    assert "textures/wood.png" in resolver
    assert "../model/model.mtl" in resolver  # inside the archive: fine
    assert "../../etc/passwd" not in resolver
    assert "/etc/passwd" not in resolver
    with pytest.raises(FileNotFoundError, match="not in the archive"):
        resolver.get("../../model.mtl")
    with pytest.raises(MeshError, match="writing"):
        resolver.write("x.png", b"")


def test_mtl_options_before_the_texture_name() -> None:
    entries = _good()
    entries["model/model.mtl"] = MTL.replace(b"map_Kd ", b"map_Kd -s 1 1 1 ")
    archive = read_archive(_zip(entries))
    assert archive.warnings == []
    assert archive.resolver().lookup("-s 1 1 1 textures/wood.png") == "model/textures/wood.png"


def test_missing_texture_is_a_warning() -> None:
    entries = _good()
    del entries["model/textures/wood.png"]
    archive = read_archive(_zip(entries))
    assert archive.warnings == [
        "the MTL refers to 'textures/wood.png', which is not in the archive"
    ]
    mesh = _load(archive)
    assert len(mesh.faces) == 1


def test_missing_mtl_is_a_warning() -> None:
    archive = read_archive(_zip({"a.obj": OBJ}))
    assert archive.warnings == ["the OBJ refers to 'model.mtl', which is not in the archive"]
    assert len(_load(archive).faces) == 1


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("../x.png", r"'\.\.' in its path"),
        ("a/../../b.png", r"'\.\.' in its path"),
        ("/etc/passwd", "absolute path"),
        ("C:/Windows/x.png", "absolute path"),
        ("..\\x.png", r"'\.\.' in its path"),
        ("\\\\server\\x.png", "absolute path"),
    ],
)
def test_path_tricks(name: str, message: str) -> None:
    with pytest.raises(MeshError, match=message):
        read_archive(_zip({**_good(), name: b"x"}))


def test_nul_in_a_name() -> None:
    data = _zip({**_good(), "a_b.png": b"x"}).replace(b"a_b.png", b"a\0b.png")
    with pytest.raises(MeshError, match="NUL"):
        read_archive(data)


def test_backslashes_are_folders() -> None:
    entries = {"m\\model.obj": OBJ, "m\\model.mtl": MTL, "m\\textures\\wood.png": _png()}
    archive = read_archive(_zip(entries))
    assert archive.obj_name == "m/model.obj"
    assert archive.warnings == []


def test_duplicate_names_after_normalization() -> None:
    with pytest.raises(MeshError, match=r"holds 'a/b\.obj' twice"):
        read_archive(_zip({"a/b.obj": OBJ, "a/./b.obj": OBJ}))


def test_symlink_entry() -> None:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as zf:
        zf.writestr("a.obj", OBJ)
        link = zipfile.ZipInfo("link.png")
        link.external_attr = (stat.S_IFLNK | 0o777) << 16
        zf.writestr(link, "/etc/passwd")
    with pytest.raises(MeshError, match=r"'link\.png' is a symbolic link"):
        read_archive(out.getvalue())


@pytest.fixture(scope="module")
def gigabyte_bomb() -> bytes:
    """1 GiB of zeros, deflated (about 1 MB), written in 1 MiB pieces."""
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("a.obj", OBJ)
        with zf.open("bomb.png", "w", force_zip64=True) as stream:
            piece = bytes(1 << 20)
            for _ in range(1024):
                stream.write(piece)
    return out.getvalue()


def test_zip_bomb_refused_before_decompressing(
    gigabyte_bomb: bytes, monkeypatch: pytest.MonkeyPatch
) -> None:
    opened: list[str] = []
    real_open = zipfile.ZipFile.open

    def spy(self: zipfile.ZipFile, name: object, *args: object, **kwargs: object) -> object:
        opened.append(str(getattr(name, "filename", name)))
        return real_open(self, name, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(zipfile.ZipFile, "open", spy)
    with pytest.raises(MeshTooLarge, match=r"entry 'bomb.png' expands \d+x"):
        read_archive(gigabyte_bomb, ArchiveLimits(max_total_bytes=2 << 30))
    assert opened == []


def test_zip_bomb_over_the_total(gigabyte_bomb: bytes) -> None:
    with pytest.raises(MeshTooLarge, match="expands to 1073741"):
        read_archive(gigabyte_bomb, ArchiveLimits(max_total_bytes=1 << 29, max_ratio=1e6))


def test_lying_sizes_stop_at_the_limit(
    gigabyte_bomb: bytes, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Were the declared sizes small, the bounded reader stops at the limit, early."""
    bomb_size = zipfile.ZipFile(io.BytesIO(gigabyte_bomb)).getinfo("bomb.png").file_size
    limits = ArchiveLimits(max_total_bytes=8 << 20, max_ratio=1e6)
    real = archive_module._check_total
    totals: list[int] = []

    def declared_small(total: int, size: int, limits: ArchiveLimits) -> None:
        totals.append(total)
        real(total if len(totals) > 1 else 0, size, limits)  # the first: the declared

    monkeypatch.setattr(archive_module, "_check_total", declared_small)
    start = time.perf_counter()
    with pytest.raises(MeshTooLarge, match="at most 8388608"):
        read_archive(gigabyte_bomb, limits)
    assert time.perf_counter() - start < 10
    assert max(totals[1:]) <= (8 << 20) + (1 << 16) < bomb_size


def test_overall_ratio() -> None:
    entries = {"a.obj": OBJ, **{f"t{i}.png": bytes(600_000) for i in range(4)}}
    limits = ArchiveLimits(ratio_min_bytes=1 << 21)  # no entry alone, but the whole
    with pytest.raises(MeshTooLarge, match="the archive expands"):
        read_archive(_zip(entries), limits)


def test_too_many_entries() -> None:
    entries = {"a.obj": OBJ, **{f"t{i}.png": b"x" for i in range(20)}}
    with pytest.raises(MeshTooLarge, match="21 entries; at most 10"):
        read_archive(_zip(entries), ArchiveLimits(max_entries=10))


def test_two_objs() -> None:
    data = _zip({"a.obj": OBJ, "b/c.OBJ": OBJ})
    with pytest.raises(MeshError, match=r"holds 2 \.obj files \('a.obj', 'b/c.OBJ'\)"):
        read_archive(data)
    assert read_archive(data, obj_name="b/c.OBJ").obj_name == "b/c.OBJ"


def test_named_obj_missing() -> None:
    with pytest.raises(MeshError, match=r"no file 'x\.obj'"):
        read_archive(_zip({"a.obj": OBJ}), obj_name="x.obj")


def test_no_obj() -> None:
    with pytest.raises(MeshError, match=r"holds no \.obj file"):
        read_archive(_zip({"model.mtl": MTL, "folder/": b""}))


@pytest.mark.parametrize("data", [b"", b"not a zip at all", OBJ, b"PK\x03\x04" + bytes(40)])
def test_not_a_zip(data: bytes) -> None:
    with pytest.raises(MeshError, match="not a readable zip"):
        read_archive(data)


def test_corrupt_entry() -> None:
    data = bytearray(_zip({"a.obj": OBJ * 50}))
    data[60] ^= 0xFF  # inside the deflated OBJ
    with pytest.raises(MeshError, match=r"cannot read the archive entry 'a\.obj'"):
        read_archive(bytes(data))


def test_limits_from_settings() -> None:
    assert ArchiveLimits().max_total_bytes == Settings().max_archive_bytes
    assert ArchiveLimits.from_settings(Settings(max_archive_bytes=123)).max_total_bytes == 123


# ------------------------------------------------------------- through the mesh loader


def _png_header(width: int, height: int) -> bytes:
    """A PNG that declares width x height RGB pixels and holds almost no data (decoding it
    would fail): what a texture bomb's header looks like."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        crc = zlib.crc32(kind + body) & 0xFFFFFFFF
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", crc)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    idat = zlib.compress(bytes(64))
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def test_zip_upload_loads_with_its_texture() -> None:
    loaded = load_mesh(_zip(_good()), "zip", colors=True)
    assert loaded.triangles.shape == (1, 3, 3)
    assert loaded.warnings == []
    colors = loaded.colors
    assert colors is not None
    assert colors.uv is not None
    assert [t.pixels.shape for t in colors.textures] == [(8, 8, 4)]
    material = colors.materials[int(colors.material[0])]
    assert material.texture == 0
    assert material.factor == (1.0, 1.0, 1.0)
    np.testing.assert_array_equal(colors.uv[0], [[0, 0], [1, 0], [0, 1]])


def test_zip_is_told_by_its_bytes_and_builds_geometry_alone() -> None:
    data = _zip(_good())
    assert detect_type(data) == "zip"
    assert load_triangles(data).shape == (1, 3, 3)
    assert load_mesh(data).warnings == []  # without colours its MTL and images are not read


def test_zip_missing_texture_is_a_warning_and_its_factor_colours() -> None:
    entries = _good()
    entries["model/model.mtl"] = MTL.replace(b"Kd 1 1 1", b"Kd 0.5 0.25 1")
    del entries["model/textures/wood.png"]
    loaded = load_mesh(_zip(entries), "zip", colors=True)
    assert (
        loaded.warnings[0] == "the MTL refers to 'textures/wood.png', which is not in the archive"
    )
    assert "could not be read; its factor alone is used" in loaded.warnings[1]
    colors = loaded.colors
    assert colors is not None
    assert colors.materials[int(colors.material[0])] == Material((0.5, 0.25, 1.0), -1)


@pytest.mark.parametrize("name", ["../x.png", "/etc/passwd", "a/../../b.png", "C:/x.png"])
def test_zip_path_tricks_through_the_loader(name: str) -> None:
    with pytest.raises(MeshError, match="path"):
        load_mesh(_zip({**_good(), name: b"x"}), "zip", colors=True)


def test_zip_bomb_through_the_loader(gigabyte_bomb: bytes) -> None:
    with pytest.raises(MeshTooLarge, match="expands"):
        load_mesh(gigabyte_bomb, "zip", colors=True)


@pytest.mark.parametrize(
    ("limits", "message"),
    [
        (
            MeshLimits(texture_pixels=63),
            r"texture 'textures/wood.png' has 8 x 8 = 64 pixels; at most 63",
        ),
        (MeshLimits(total_texture_pixels=63), "more than 63 pixels in all"),
    ],
)
def test_texture_over_the_pixel_limits(limits: MeshLimits, message: str) -> None:
    with pytest.raises(MeshTooLarge, match=message):
        load_mesh(_zip(_good()), "zip", colors=True, limits=limits)


def test_texture_bomb_refused_on_its_header() -> None:
    """Declared sizes are checked before anything decodes the image (it holds no pixels)."""
    entries = _good()
    entries["model/textures/wood.png"] = _png_header(10_000, 10_000)
    with pytest.raises(MeshTooLarge, match="10000 x 10000 = 100000000 pixels"):
        load_mesh(_zip(entries), "zip", colors=True)
    entries["model/textures/wood.png"] = _png_header(40_000, 40_000)
    with pytest.raises(MeshTooLarge, match="too large to decode"):
        load_mesh(_zip(entries), "zip", colors=True)


def test_map_kd_options(tmp_path: Path) -> None:
    """``-clamp on`` clamps both ways; other options are ignored with a warning; an OBJ
    given by path reads the files beside it."""
    for name, data in _good().items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(data)
    mtl = tmp_path / "model/model.mtl"
    mtl.write_bytes(MTL.replace(b"map_Kd ", b"map_Kd -clamp on -s 2 2 1 "))
    loaded = load_mesh(tmp_path / "model/model.obj", colors=True, allow_external=True)
    assert loaded.colors is not None
    assert [t.wrap for t in loaded.colors.textures] == [(WRAP_CLAMP, WRAP_CLAMP)]
    assert loaded.warnings == ["material 'wood': map_Kd option -s is ignored"]
    alone = load_mesh(tmp_path / "model/model.obj", colors=True)  # no other file opened
    assert alone.colors is not None
    assert alone.colors.textures == []
    assert alone.warnings == [
        "the mesh has no colour information: the default colour (200, 200, 200) (sRGB) is used"
    ]
