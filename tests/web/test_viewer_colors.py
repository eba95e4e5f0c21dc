"""The viewer's colours in a real headless Chromium: a box whose two halves have two
colours (each a gradient, so the SVCC stream has weighted blocks), stored in a live
service as a version 2 file; the viewer's picture against the OpenCL tracer's colours of
the same camera rays, shaded as the viewer's shader does (linear albedo x the light)."""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray
from PIL import Image

from svdag import voxel_order
from svdag.format import encode
from svdag_service.builder.color_encode import ColorEncoder
from svdag_service.builder.materials import srgb8_to_linear
from svdag_service.builder.reduce import dag_from_voxels
from svdag_service.storage.store import DagStore
from svdag_service.tracer.layout import load_dag
from svdag_service.tracer.tracing import trace_grid
from tests.live_service import Service
from tests.web.conftest import PAGE_SECONDS, canvas_pixels, png_pixels, silhouette, wait_for

pytestmark = pytest.mark.browser

DEPTH = 7
VIEW = {"width": 160, "height": 120, "azimuth": 30, "elevation": 25, "fov": 45, "shadows": 0}


def two_colour_box() -> tuple[NDArray[np.int64], NDArray[np.uint8]]:
    """(n, 3) voxels of a box in the 2^7 grid, in depth-first order, and their (n, 3)
    sRGB colours: reddish where x < 64, bluish elsewhere, each brightening along y."""
    r = np.arange(32, 96)
    ijk = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)
    ijk = ijk[np.argsort(voxel_order.depth_first_key(ijk, DEPTH), kind="stable")]
    shade = (ijk[:, 1] - 32).astype(np.int64)  # 0 .. 63
    red = np.stack([150 + shade, 30 + shade // 4, 30 + shade // 4], axis=1)
    blue = np.stack([30 + shade // 4, 60 + shade // 2, 150 + shade], axis=1)
    rgb = np.where((ijk[:, :1] < 64), red, blue).astype(np.uint8)
    return ijk, rgb


def _encoded(rgb: NDArray[np.uint8]) -> bytes:
    """The SVCC stream of ``rgb`` (lossless) by the builder's OpenCL encoder (the same
    stream as :func:`svdag.colors.encode`, in a fraction of the time)."""
    encoder = ColorEncoder(0)
    encoder.add(rgb)
    return encoder.finish()


@pytest.fixture(scope="module")
def coloured(service: Service) -> tuple[str, bytes]:
    """The box's file stored in the service: (its id, its bytes)."""
    ijk, rgb = two_colour_box()
    data = encode(
        dag_from_voxels(ijk, DEPTH),
        voxels=len(ijk),
        origin=(0.0, 0.0, 0.0),
        voxel_size=1.0,
        colors=_encoded(rgb),
    )
    dag_id = hashlib.sha256(data).hexdigest()
    DagStore(service.data / "dags", service.data / "tmp").put(dag_id, data, {})
    return dag_id, data


def expected_picture(data: bytes, cam: dict[str, Any]) -> NDArray[np.float64]:
    """(h, w, 3) 0..255: per pixel the tracer's hit colour, linear, times the light of
    its face (render.h's 0.25 + 0.20 + 0.55 direct, no shadows), gamma 2.2; NaN for misses."""
    w, h = cam["width"], cam["height"]
    px, py = np.meshgrid(np.arange(w), np.arange(h))
    u = (2.0 * (px + 0.5) / w - 1.0).reshape(-1, 1)
    v = (1.0 - 2.0 * (py + 0.5) / h).reshape(-1, 1)
    f, right, up = (np.array(cam[k]) for k in ("forward", "right", "up"))
    d = f + u * right + v * up
    o = np.broadcast_to(np.array(cam["eye"]), d.shape)
    hits = trace_grid(load_dag(data), o, d, colors=True)
    assert hits.color is not None
    light = np.array(cam["light"])
    a = hits.axis.astype(np.int64)
    rows = np.arange(len(a))
    sign = np.where(d[rows, np.maximum(a, 0)] > 0, -1.0, 1.0)
    direct = np.where(a < 0, 0.5, np.maximum(sign * light[np.maximum(a, 0)], 0.0))
    rgb = srgb8_to_linear(hits.color) * (0.45 + 0.55 * direct)[:, None]
    out = 255.0 * np.clip(rgb, 0.0, 1.0) ** (1.0 / 2.2)
    out[~np.isfinite(hits.t)] = np.nan
    return out.reshape(h, w, 3)


def test_viewer_shows_the_colours(
    service: Service, browser: Any, coloured: tuple[str, bytes], shots: Any
) -> None:
    dag_id, data = coloured
    query = "&".join(f"{k}={v}" for k, v in VIEW.items())
    browser.get(f"{service.url}/view/{dag_id}?{query}")

    def settled(d: Any) -> str | None:
        """ "error", or data-svdag-colours once it is not "loading"."""
        page, colours = d.execute_script(
            "const e = document.documentElement.dataset; return [e.svdag, e.svdagColours];"
        )
        if page == "error":
            return "error"
        return colours if colours not in (None, "loading") else None

    state = wait_for(browser, settled, "the viewer's colours", PAGE_SECONDS)
    error = browser.execute_script("return window.svdagViewer.error")
    assert state == "colours", (state, error)
    seen = canvas_pixels(browser).astype(np.float64)
    Image.fromarray(seen.astype(np.uint8)).save(shots / "viewer-colours.png")  # the canvas

    cam = service.http.get(f"/dag/{dag_id}/camera", params={**VIEW}).json()
    want = expected_picture(data, cam)
    hit = ~np.isnan(want[..., 0])
    png = service.http.get(f"/dag/{dag_id}/render.png", params={**VIEW, "samples": 1})
    shape = silhouette(png_pixels(png.content))
    assert (shape == hit).mean() > 0.99  # the tracer's rays are render.png's
    both = hit & silhouette(seen.astype(np.uint8))
    assert both.sum() > 0.95 * hit.sum() > 0.1 * hit.size
    diff = np.abs(seen[both] - want[both]).mean(axis=1)
    assert diff.mean() < 4.0, diff.mean()
    # Both colours, each where the tracer has it (red channel above blue, or below).
    reddish = want[..., 0] > want[..., 2]
    for side in (reddish & both, ~reddish & both):
        assert side.sum() > 0.2 * both.sum()
        agree = (seen[side][:, 0] > seen[side][:, 2]) == reddish[side]
        assert agree.mean() > 0.98
