"""The browser viewer (``GET /view/{id}``) in headless Chromium over loopback: time to the
first frame and to full detail for the bunny at depths 10 and 13, and frames a second at
1280x720, with WebGL2 through SwiftShader (software rendering on this machine's CPU).

``svdag serve`` with one worker on a temporary data directory builds the DAGs first (not
timed). Each measurement opens a fresh browser (an empty cache), loads the viewer and reads
``window.svdagViewer.timings`` (milliseconds since the navigation started); then the same
page again in that browser (the DAG's levels come from the browser's cache); then
``svdagViewer.benchmark(frames)`` draws frames while turning the camera. With
``--screenshots DIR`` it saves ``dashboard.png`` and ``viewer.png`` there (the README's).
Installs Debian's ``chromium`` and ``chromium-driver`` when missing.

    python bench/bench_viewer.py [--depths 10 13] [--frames 5] [--screenshots docs/screenshots]
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

from paths import MESHES

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
WAIT_SECONDS = 900


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def cpu_name() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.machine()


def ensure_chromium() -> None:
    if os.access(CHROMIUM, os.X_OK) and os.access(CHROMEDRIVER, os.X_OK):
        return
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    subprocess.run(["apt-get", "update", "-qq"], env=env, check=True)
    subprocess.run(
        ["apt-get", "install", "-y", "-qq", "chromium", "chromium-driver"], env=env, check=True
    )


def start_service(data: Path, port: int) -> subprocess.Popen[bytes]:
    env = {
        **os.environ,
        "SVDAG_DATA": str(data),
        "SVDAG_RATE_RENDER": "0",
        "SVDAG_LOG_LEVEL": "warning",
        "SVDAG_TEST_RAYS": "20000",
    }
    cmd = [sys.executable, "-m", "svdag.cli", "serve", "--workers", "1", "--port", str(port)]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)


def wait_ready(http: httpx.Client) -> None:
    deadline = time.monotonic() + WAIT_SECONDS
    while time.monotonic() < deadline:
        try:
            if http.get("/readyz").status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise SystemExit("bench_viewer: the service did not get ready")


def build(http: httpx.Client, mesh: Path, depth: int) -> str:
    r = http.post("/build", files={"mesh": (mesh.name, mesh.read_bytes())}, data={"depth": depth})
    r.raise_for_status()
    dag_id = str(r.json()["id"])
    deadline = time.monotonic() + WAIT_SECONDS
    while time.monotonic() < deadline:
        job = http.get(f"/jobs/{dag_id}").json()
        if job["status"] == "done":
            return dag_id
        if job["status"] not in ("queued", "running"):
            raise SystemExit(f"bench_viewer: the build failed: {job}")
        time.sleep(0.2)
    raise SystemExit("bench_viewer: the build took too long")


def browser() -> Any:
    from selenium import webdriver

    options = webdriver.ChromeOptions()
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                "--force-device-scale-factor=1", "--window-size=1280,720"):  # fmt: skip
        options.add_argument(arg)
    options.binary_location = CHROMIUM
    driver = webdriver.Chrome(options=options, service=webdriver.ChromeService(CHROMEDRIVER))
    driver.set_page_load_timeout(WAIT_SECONDS)
    driver.set_script_timeout(WAIT_SECONDS)
    return driver


def load_viewer(driver: Any, url: str) -> dict[str, Any]:
    """Open the viewer; its timings once it shows full detail (ms since navigation)."""
    driver.get(url)
    deadline = time.monotonic() + WAIT_SECONDS
    while time.monotonic() < deadline:
        state = driver.execute_script(
            "const d = document.documentElement.dataset;"
            "return [d.svdag, d.svdagDetail, window.svdagViewer && window.svdagViewer.timings,"
            " window.svdagViewer && window.svdagViewer.error];"
        )
        if state[0] == "error":
            raise SystemExit(f"bench_viewer: the viewer failed: {state[3]}")
        if state[1] in ("full", "limited") and state[2]["fullDetail"] is not None:
            timings: dict[str, Any] = state[2]
            timings["detail"] = state[1]
            return timings
        time.sleep(0.05)
    raise SystemExit("bench_viewer: the viewer did not reach full detail")


def measure(base: str, dag_id: str, size: int, frames: int) -> dict[str, Any]:
    url = f"{base}/view/{dag_id}?width=1280&height=720"
    driver = browser()
    try:
        cold = load_viewer(driver, url)
        warm = load_viewer(driver, url)
        fps = float(driver.execute_script(f"return window.svdagViewer.benchmark({frames});"))
    finally:
        driver.quit()
    return {"bytes": size, "cold": cold, "warm": warm, "fps": fps}


def screenshots(base: str, dag_id: str, folder: Path) -> None:
    """dashboard.png (1280x1350) and viewer.png (the viewer filling a 1280x800 window)."""
    folder.mkdir(parents=True, exist_ok=True)
    driver = browser()
    try:
        driver.set_window_size(1280, 1350)
        driver.get(base + "/")
        deadline = time.monotonic() + WAIT_SECONDS
        while time.monotonic() < deadline:
            done = driver.execute_script(
                "return document.documentElement.dataset.svdag === 'ready' &&"
                " [...document.querySelectorAll('.dag img')].every(i => i.complete &&"
                " i.naturalWidth > 0) && document.querySelectorAll('.dag dd').length > 0;"
            )
            if done:
                break
            time.sleep(0.2)
        driver.save_screenshot(str(folder / "dashboard.png"))
        driver.set_window_size(1280, 800)
        load_viewer(driver, f"{base}/view/{dag_id}")
        driver.save_screenshot(str(folder / "viewer.png"))
    finally:
        driver.quit()


def report(results: dict[int, dict[str, Any]]) -> None:
    print(f"CPU: {cpu_name()} ({os.cpu_count()} cores); WebGL2 through SwiftShader")
    print(
        "| bunny | DAG bytes | first frame | full detail | again (cached): first, full | fps "
        "1280x720 |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for depth, r in results.items():
        cold, warm = r["cold"], r["warm"]
        note = "" if cold["detail"] == "full" else f" ({cold['detail']})"
        print(f"| depth {depth} | {r['bytes'] / 1e6:.1f} MB | {cold['firstFrame'] / 1000:.2f} s "
              f"| {cold['fullDetail'] / 1000:.2f} s{note} | {warm['firstFrame'] / 1000:.2f} s, "
              f"{warm['fullDetail'] / 1000:.2f} s | {r['fps']:.2f} |")  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--depths", type=int, nargs="+", default=[10, 13])
    parser.add_argument("--frames", type=int, default=5, help="frames drawn for the fps")
    parser.add_argument("--screenshots", type=Path, help="save dashboard.png and viewer.png here")
    parser.add_argument("--no-figures", action="store_true", help="the screenshots alone")
    args = parser.parse_args()
    ensure_chromium()
    data = Path(tempfile.mkdtemp(prefix="svdag-bench-viewer-"))
    port = free_port()
    serve = start_service(data, port)
    base = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=base, timeout=600) as http:
            wait_ready(http)
            ids = {d: build(http, MESHES / "stanford_bunny.obj", d) for d in args.depths}
            results = {}
            for depth, dag_id in ids.items():
                if args.no_figures:
                    break
                size = int(http.head(f"/dag/{dag_id}").headers["content-length"])
                results[depth] = measure(base, dag_id, size, args.frames)
        if results:
            report(results)
        if args.screenshots is not None:
            screenshots(base, ids[min(ids)], args.screenshots)
    finally:
        serve.terminate()
        serve.wait(60)
        shutil.rmtree(data, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
