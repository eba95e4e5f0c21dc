"""The web pages' tests: a real service and a real headless Chromium (Debian's ``chromium``
and ``chromium-driver``, installed with apt-get when missing), WebGL2 through SwiftShader,
driven with selenium.

Waits are generous upper bounds (software WebGL on a busy 2-core machine takes seconds a
frame); no assertion depends on how fast anything is.
"""

from __future__ import annotations

import base64
import io
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray
from PIL import Image

from tests.live_service import MESHES, Service
from tests.system_packages import apt_install

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
PAGE_SECONDS = 300
"""Longest wait for a page state (a software-rendered frame takes seconds here)."""

BUNNY = MESHES / "stanford_bunny.obj"


def _install_chromium() -> str | None:
    """Install Debian's chromium and chromium-driver when missing; why not, or None."""
    if os.access(CHROMIUM, os.X_OK) and os.access(CHROMEDRIVER, os.X_OK):
        return None
    return apt_install("chromium", "chromium-driver", recommends=True)


@pytest.fixture(scope="session")
def chromium() -> str:
    """The chromedriver's path, chromium installed (the test set-up installs it)."""
    problem = _install_chromium()
    if problem is not None:
        pytest.fail(problem)
    return CHROMEDRIVER


def new_browser(driver_path: str, width: int = 1280, height: int = 900) -> Any:
    """A headless Chromium with WebGL2 through SwiftShader, its console log kept."""
    from selenium import webdriver

    options = webdriver.ChromeOptions()
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-dev-shm-usage",
        "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
        "--force-device-scale-factor=1",
        f"--window-size={width},{height}",
    ):
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    options.binary_location = CHROMIUM
    return webdriver.Chrome(options=options, service=webdriver.ChromeService(driver_path))


@pytest.fixture(scope="module")
def browser(chromium: str) -> Iterator[Any]:
    driver = new_browser(chromium)
    driver.set_page_load_timeout(PAGE_SECONDS)
    try:
        yield driver
    finally:
        driver.quit()


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    """One API process with one worker for the module."""
    svc = Service(tmp_path_factory.mktemp("web") / "data")
    try:
        svc.start_api(workers=1)
        yield svc
    finally:
        svc.close()


def wait_for(
    driver: Any, check: Callable[[Any], Any], what: str, timeout: float = PAGE_SECONDS
) -> Any:
    """``check(driver)`` once it is truthy; fails naming ``what`` and the console log."""
    deadline = time.monotonic() + timeout
    while True:
        value = check(driver)
        if value:
            return value
        if time.monotonic() > deadline:
            logs = "\n".join(str(e) for e in driver.get_log("browser"))
            pytest.fail(f"no {what} after {timeout:.0f} s; browser log:\n{logs}")
        time.sleep(0.2)


def page_state(driver: Any) -> dict[str, Any]:
    """``<html data-svdag-*>`` of the page, and the viewer's error if any."""
    state: dict[str, Any] = driver.execute_script(
        "const d = document.documentElement.dataset;"
        "return {state: d.svdag, level: d.svdagLevel, levels: d.svdagLevels,"
        " detail: d.svdagDetail, error: window.svdagViewer ? window.svdagViewer.error : null};"
    )
    return state


def wait_viewer(driver: Any, until: tuple[str, ...] = ("full",)) -> dict[str, Any]:
    """The viewer's state once its detail is one of ``until`` (or it shows an error)."""

    def settled(d: Any) -> dict[str, Any] | None:
        state = page_state(d)
        return state if state["state"] == "error" or state["detail"] in until else None

    found: dict[str, Any] = wait_for(driver, settled, f"viewer detail {until}")
    return found


def canvas_pixels(driver: Any) -> NDArray[np.uint8]:
    """The viewer's canvas as (height, width, 3) uint8, exactly its pixels."""
    data = driver.execute_script(
        "return document.getElementById('canvas').toDataURL('image/png').split(',')[1];"
    )
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB"))


def png_pixels(data: bytes) -> NDArray[np.uint8]:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def background(height: int) -> NDArray[np.int64]:
    """render.h's background of each row: (height, 3), 8-bit gamma-encoded."""
    v = 1.0 - 2.0 * (np.arange(height) + 0.5) / height
    s = 0.5 + 0.5 * v
    linear = np.stack([0.80 - 0.25 * s, 0.84 - 0.20 * s, 0.90 - 0.10 * s], axis=-1)
    return (255.0 * linear ** (1 / 2.2) + 0.5).astype(np.int64)


def silhouette(img: NDArray[np.uint8]) -> NDArray[np.bool_]:
    """The pixels that are not the background (a ray that hit)."""
    bg = background(img.shape[0])[:, None, :]
    return np.asarray(np.abs(img.astype(np.int64) - bg).max(axis=2) > 2)


def build(service: Service, mesh: Path, depth: int) -> str:
    """A DAG of ``mesh`` at ``depth`` built through the API: its id."""
    r = service.upload(mesh.read_bytes(), mesh.name, depth=depth)
    assert r.status_code in (200, 202), r.text
    job = service.wait_job(r.json()["id"])
    assert job["status"] == "done", job
    dag_id: str = job["id"]
    return dag_id


@pytest.fixture(scope="session")
def shots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Where the browser tests save their screenshots (``SVDAG_SCREENSHOTS`` if set)."""
    where = os.environ.get("SVDAG_SCREENSHOTS")
    folder = Path(where) if where else tmp_path_factory.mktemp("screenshots")
    folder.mkdir(parents=True, exist_ok=True)
    return folder
