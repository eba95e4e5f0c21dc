"""The pages' HTTP side, without a browser: the files, their headers, /docs with no CDN,
GET /dag/{id}/camera against the renderer's camera, render.png's framing and samples."""

from __future__ import annotations

import re
from typing import Any

import numpy as np
import pytest

from svdag import format as svdag_format
from svdag.grid import Grid
from svdag_service.tracer import camera, render
from svdag_service.tracer.layout import occupied_box
from svdag_service.web import assets
from tests.live_service import MESHES, Service
from tests.web.conftest import build, png_pixels, silhouette

STATIC = ("app.js", "api.js", "camera.js", "dag-stream.js", "viewer.js", "style.css",
          "trace.frag.glsl", "index.html", "viewer.html")  # fmt: skip


@pytest.fixture(scope="module")
def dag_id(service: Service) -> str:
    return build(service, MESHES / "suzanne.obj", 7)


def test_the_package_holds_every_page_file() -> None:
    assert set(STATIC) <= set(assets())


@pytest.mark.parametrize(("path", "kind"), [("/", "text/html"), ("/view/abc", "text/html")])
def test_pages_are_served_with_a_strict_policy(service: Service, path: str, kind: str) -> None:
    r = service.http.get(path)
    assert r.status_code == 200
    assert r.headers["content-type"].startswith(kind)
    assert "default-src 'self'" in r.headers["content-security-policy"]
    assert r.headers["x-content-type-options"] == "nosniff"
    again = service.http.get(path, headers={"If-None-Match": r.headers["etag"]})
    assert again.status_code == 304


def test_static_files_and_unknown_ones(service: Service) -> None:
    types = {".js": "text/javascript", ".css": "text/css", ".glsl": "text/plain"}
    for name in STATIC:
        r = service.http.get(f"/static/{name}")
        assert r.status_code == 200, name
        suffix = name[name.rindex(".") :]
        if suffix in types:
            assert r.headers["content-type"].startswith(types[suffix])
    for bad in ("nope.js", "..%2Fpages.py", "%2e%2e"):
        r = service.http.get(f"/static/{bad}")
        assert r.status_code == 404
        assert r.headers["content-type"] == "application/problem+json"


def test_pages_reference_only_their_own_files(service: Service) -> None:
    for page in ("/", "/view/x"):
        html = service.http.get(page).text
        for url in re.findall(r"""(?:src|href)=["']([^"']+)["']""", html):
            assert not re.match(r"[a-z]+://|//", url), url
            if url.startswith("/static/"):
                assert service.http.get(url).status_code == 200, url
    # The scripts import modules by relative paths only.
    for name in STATIC:
        if name.endswith(".js"):
            text = service.http.get(f"/static/{name}").text
            assert "http://" not in text
            assert "https://" not in text
            for module in re.findall(r'from "([^"]+)"', text):
                assert module.startswith("./"), (name, module)


def test_docs_load_nothing_from_outside(service: Service) -> None:
    html = service.http.get("/docs").text
    urls = [u for pair in re.findall(r"""(?:src|href)=["']([^"']+)["']|url: '([^']+)'""", html)
            for u in pair if u]  # fmt: skip
    assert len(urls) >= 4  # the script, the style sheet, the icon, the document
    for url in urls:
        assert url.startswith("/"), url
        assert not url.startswith("//"), url
        r = service.http.get(url)
        assert r.status_code == 200, url
    assert "cdn" not in html.lower()
    script = service.http.get("/docs/assets/swagger-ui-bundle.js")
    assert script.headers["content-type"].startswith("text/javascript")
    assert len(script.content) > 100_000
    assert service.http.get("/docs/assets/other.js").status_code == 404


def test_camera_is_the_renderers(service: Service, dag_id: str) -> None:
    params = {"width": 200, "height": 100, "azimuth": 30.004, "elevation": 20, "fov": 50}
    r = service.http.get(f"/dag/{dag_id}/camera", params=params)
    assert r.status_code == 200, r.text
    got: dict[str, Any] = r.json()
    data = service.http.get(f"/dag/{dag_id}").content
    f = svdag_format.decode(data)
    grid = Grid.from_header(f.header)
    box = occupied_box(f.words, grid.depth)
    assert (tuple(got["box_lo"]), tuple(got["box_hi"])) == box
    # The renderer's camera floats (with the angle quantized as render.png's).
    cam = render.camera(grid, 200, 100, 30.0, 20.0, 50.0, box, "box")
    for at, name in ((0, "eye"), (3, "forward"), (6, "right"), (9, "up"), (12, "light")):
        np.testing.assert_array_equal(cam[at : at + 3], np.array(got[name], dtype=np.float32))
    where = camera.orbit(grid.size, box, "box", 30.0, 20.0, 50.0, 2.0)
    assert got["orbit"]["distance"] == pytest.approx(where.distance)
    grid_cam = service.http.get(f"/dag/{dag_id}/camera", params={**params, "framing": "grid"})
    assert grid_cam.json()["orbit"]["centre"] == [grid.size / 2] * 3


@pytest.mark.parametrize(
    "params",
    [{"width": 0}, {"fov": 180}, {"azimuth": "nan"}, {"framing": "tight"}, {"width": "1_0"}],
)
def test_bad_camera_parameters_are_422(
    service: Service, dag_id: str, params: dict[str, Any]
) -> None:
    r = service.http.get(f"/dag/{dag_id}/camera", params=params)
    assert r.status_code == 422, (params, r.text)
    assert r.headers["content-type"] == "application/problem+json"


def test_camera_of_unknown_dag(service: Service) -> None:
    assert service.http.get(f"/dag/{'0' * 64}/camera").status_code == 404


def test_render_frames_the_box_by_default(service: Service, dag_id: str) -> None:
    size = {"width": 96, "height": 72, "samples": 1}
    box = silhouette(png_pixels(service.http.get(f"/dag/{dag_id}/render.png", params=size).content))
    grid = silhouette(
        png_pixels(
            service.http.get(
                f"/dag/{dag_id}/render.png", params={**size, "framing": "grid"}
            ).content
        )
    )
    assert box.mean() > 1.3 * grid.mean()


def test_render_samples_smooth_edges_and_are_bounded(service: Service, dag_id: str) -> None:
    url = f"/dag/{dag_id}/render.png"
    size = {"width": 96, "height": 72}
    one = png_pixels(service.http.get(url, params={**size, "samples": 1}).content)
    auto = service.http.get(url, params=size)
    assert auto.status_code == 200
    four = png_pixels(service.http.get(url, params={**size, "samples": 4}).content)
    assert np.array_equal(png_pixels(auto.content), four)  # the default at this size: 4
    colours = [len(np.unique(img.reshape(-1, 3), axis=0)) for img in (one, four)]
    assert colours[0] < colours[1]
    for bad in ({"samples": 0}, {"samples": 65}, {"samples": "2.5"}, {"samples": 17}):
        r = service.http.get(url, params={"width": 16, "height": 16, **bad})
        assert r.status_code == 422, (bad, r.text)
    schema = service.http.get("/openapi.json").json()
    op = schema["paths"]["/dag/{dag_id}/render.png"]["get"]
    (samples,) = (p["schema"] for p in op["parameters"] if p["name"] == "samples")
    assert samples["maximum"] == 16
    (framing,) = (p["schema"] for p in op["parameters"] if p["name"] == "framing")
    assert set(framing["enum"]) == {"box", "grid"}
