"""The parameters of a rendered view: defaults and limits.

Kept apart from :mod:`svdag_service.tracer.render` (which needs OpenCL) so that the API can
check a request before it touches a device.
"""

from __future__ import annotations

import math

MAX_SIZE = 4096
MAX_AO = 256
# The default view (also the render endpoint's): a three-quarter view from above.
DEFAULT_WIDTH, DEFAULT_HEIGHT = 640, 480
DEFAULT_AZIMUTH = 45.0  # degrees
DEFAULT_ELEVATION = 30.0  # degrees
DEFAULT_FOV = 40.0  # degrees, vertical


def _check(name: str, ok: bool, value: object) -> None:
    if not ok:
        raise ValueError(f"bad {name}: {value!r}")


def validate(
    width: int, height: int, azimuth: float, elevation: float, fov: float, ao: int
) -> None:
    """Raise :class:`ValueError` naming the first bad parameter.

    Args:
        width, height: pixels, 1..4096.
        azimuth: degrees, any finite value.
        elevation: degrees, -90..90.
        fov: vertical field of view, degrees, strictly between 0 and 180.
        ao: ambient-occlusion rays per pixel, 0..256.
    """
    for name, size in (("width", width), ("height", height)):
        _check(name, isinstance(size, int) and not isinstance(size, bool), size)
        _check(name, 1 <= size <= MAX_SIZE, size)
    _check("azimuth", math.isfinite(azimuth), azimuth)
    _check("elevation", math.isfinite(elevation) and -90.0 <= elevation <= 90.0, elevation)
    _check("fov", math.isfinite(fov) and 0.0 < fov < 180.0, fov)
    _check("ao", isinstance(ao, int) and not isinstance(ao, bool) and 0 <= ao <= MAX_AO, ao)
