"""The dashboard and the viewer in a real headless Chromium (WebGL2 through SwiftShader):
upload through the form, the job's progress and the finished entry, the viewer's first
frame, its silhouette against render.png for the same camera, the streamed refinement,
the texture limit, a missing DAG, and the JavaScript camera against the Python one."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from selenium.webdriver.common.by import By

from tests.live_service import Service
from tests.web.conftest import (
    BUNNY,
    build,
    canvas_pixels,
    page_state,
    png_pixels,
    silhouette,
    wait_for,
    wait_viewer,
)

pytestmark = pytest.mark.browser

DEPTH = 8
VIEW = {"width": 256, "height": 192, "azimuth": 30, "elevation": 20, "fov": 45}


@pytest.fixture(scope="module")
def bunny(service: Service) -> str:
    return build(service, BUNNY, DEPTH)


def query(params: dict[str, Any]) -> str:
    return "&".join(f"{k}={v}" for k, v in params.items())


def test_upload_through_the_dashboard(
    service: Service, browser: Any, tmp_path: Path, shots: Path
) -> None:
    mesh = tmp_path / "bunny-web.obj"
    mesh.write_bytes(BUNNY.read_bytes() + b"\n# uploaded from the dashboard\n")
    browser.get(service.url + "/")
    wait_for(browser, lambda d: page_state(d)["state"] == "ready", "dashboard")
    browser.find_element(By.ID, "mesh").send_keys(str(mesh))
    depth = browser.find_element(By.ID, "depth")
    depth.clear()
    depth.send_keys(str(DEPTH))
    browser.find_element(By.ID, "submit").click()
    job = wait_for(browser, lambda d: d.find_elements(By.CSS_SELECTOR, ".job"), "a job entry")[0]
    status = wait_for(
        browser,
        lambda d: job.get_attribute("data-status") in ("done", "failed") and job,
        "the job's end",
    )
    assert status.get_attribute("data-status") == "done", status.text
    assert "bunny-web.obj" in job.text
    assert "100 %" in job.text
    card = wait_for(
        browser,
        lambda d: [c for c in d.find_elements(By.CSS_SELECTOR, ".dag") if "bunny-web" in c.text],
        "the finished DAG's entry",
    )[0]
    stats = wait_for(
        browser,
        lambda d: (t := card.find_element(By.CSS_SELECTOR, "dl").text) and "test rays" in t and t,
        "its statistics",
    )
    assert "passed" in stats
    assert "bits per voxel" in stats
    wait_for(
        browser,
        lambda d: d.execute_script(
            "const i = arguments[0].querySelector('img'); return i.complete && i.naturalWidth;",
            card,
        ),
        "its thumbnail",
    )
    browser.save_screenshot(str(shots / "dashboard.png"))
    viewer = card.find_element(By.CSS_SELECTOR, "a.view")
    dag_id = card.get_attribute("data-id")
    assert viewer.get_attribute("href").endswith(f"/view/{dag_id}")
    viewer.click()
    state = wait_viewer(browser, ("coarse", "full"))
    assert state["state"] == "ready", state


def test_viewer_matches_render_png(service: Service, browser: Any, bunny: str, shots: Path) -> None:
    browser.get(f"{service.url}/view/{bunny}?{query(VIEW)}")
    state = wait_viewer(browser)
    assert state["state"] == "ready", state
    assert state["level"] == state["levels"] == str(DEPTH - 1)
    seen = canvas_pixels(browser)
    assert seen.shape == (VIEW["height"], VIEW["width"], 3)
    browser.save_screenshot(str(shots / "viewer.png"))
    png = service.http.get(f"/dag/{bunny}/render.png", params={**VIEW, "samples": 1})
    expected = png_pixels(png.content)
    a, b = silhouette(seen), silhouette(expected)
    iou = (a & b).sum() / (a | b).sum()
    assert a.mean() > 0.1
    assert iou >= 0.95, iou


def test_streaming_refines_to_the_deepest_level(service: Service, browser: Any, bunny: str) -> None:
    browser.get(f"{service.url}/view/{bunny}?{query(VIEW)}&chunk=0")
    state = wait_viewer(browser)
    assert state["state"] == "ready", state
    drawn = browser.execute_script("return window.svdagViewer.drawnLevels;")
    # The root level first, alone (a Range request a level), then deeper after each frame.
    assert drawn[0] == 1, drawn
    assert drawn[-1] == DEPTH - 1, drawn
    assert drawn == sorted(set(drawn)), drawn
    timings = browser.execute_script("return window.svdagViewer.timings;")
    assert timings["firstFrame"] <= timings["fullDetail"]


def test_texture_limit_shows_the_deepest_level_that_fits(
    service: Service, browser: Any, bunny: str
) -> None:
    header = service.http.get(f"/dag/{bunny}", headers={"Range": "bytes=0-16383"}).content
    levels = json.loads(header[16 : 16 + int.from_bytes(header[8:16], "little")])["levels"]
    fits = levels[-2]["offset"] + levels[-2]["words"]  # all but the leaves
    browser.get(f"{service.url}/view/{bunny}?{query(VIEW)}&max_words={fits}")
    state = wait_viewer(browser, ("limited",))
    assert state["state"] == "ready", state
    assert state["level"] == str(DEPTH - 2)
    detail = browser.find_element(By.ID, "detail").text
    assert "texture limits" in detail


def test_a_missing_dag_shows_an_error(service: Service, browser: Any) -> None:
    browser.get(f"{service.url}/view/{'0' * 64}")
    state = wait_for(browser, lambda d: page_state(d)["state"] == "error", "the error state")
    assert state
    message = browser.find_element(By.ID, "error")
    assert message.is_displayed()
    assert "no DAG with id" in message.text
    browser.get(f"{service.url}/view/not-an-id")
    wait_for(browser, lambda d: page_state(d)["state"] == "error", "the error state")


@pytest.mark.parametrize(
    ("framing", "azimuth", "elevation", "fov", "width", "height"),
    [("box", 30.0, 20.0, 45.0, 256, 192), ("grid", -120.0, 90.0, 10.0, 100, 300),
     ("box", 200.5, -45.0, 120.0, 640, 200)],
)  # fmt: skip
def test_javascript_camera_is_the_python_one(
    service: Service,
    browser: Any,
    bunny: str,
    framing: str,
    azimuth: float,
    elevation: float,
    fov: float,
    width: int,
    height: int,
) -> None:
    browser.get(f"{service.url}/view/{bunny}?width=8&height=8")
    wait_viewer(browser)
    params: dict[str, str | float] = {
        "framing": framing, "azimuth": azimuth, "elevation": elevation, "fov": fov,
        "width": width, "height": height,
    }  # fmt: skip
    server = service.http.get(f"/dag/{bunny}/camera", params=params).json()
    js = browser.execute_script(
        "const [s, lo, hi, f, az, el, fov, w, h] = arguments;"
        "const o = window.svdagViewer.orbitFor(s, lo, hi, f, az, el, fov, w / h);"
        "return {orbit: o, basis: window.svdagViewer.basis(o, w, h, s)};",
        server["size"], server["box_lo"], server["box_hi"], framing, azimuth, elevation, fov,
        width, height,
    )  # fmt: skip
    assert js["orbit"]["distance"] == pytest.approx(server["orbit"]["distance"], rel=1e-12)
    assert js["orbit"]["centre"] == pytest.approx(server["orbit"]["centre"], rel=1e-12)
    for name in ("eye", "forward", "right", "up", "light"):
        assert np.allclose(js["basis"][name], server[name], rtol=1e-12, atol=1e-9), name
    assert math.isfinite(js["basis"]["eye"][0])
