"""The parameters of a rendered view: defaults and limits.

Kept apart from :mod:`svdag_service.tracer.render` (which needs OpenCL) so that the API can
check a request before it touches a device.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Any

MAX_SIZE = 4096
MAX_AO = 256
# The default view (also the render endpoint's): a three-quarter view from above.
DEFAULT_WIDTH, DEFAULT_HEIGHT = 640, 480
DEFAULT_AZIMUTH = 45.0  # degrees
DEFAULT_ELEVATION = 30.0  # degrees
DEFAULT_FOV = 40.0  # degrees, vertical
DEFAULT_FRAMING = "box"  # the set voxels' box (tracer.camera); "grid": the whole grid
FRAMINGS = ("box", "grid")
MAX_SAMPLES = 64  # anti-aliasing samples a pixel
DEFAULT_SAMPLES = 4
MODERATE_PIXELS = 1920 * 1080  # above this many pixels a render takes 1 sample by default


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


ANGLE_DECIMALS = 2
"""Renders are cached with angles to 0.01 degree: the cache's keys are a finite set."""


@dataclass(frozen=True)
class View:
    """One camera and lighting: what ``render.png`` and the viewer take (checked when
    made: :class:`ValueError` names the first bad field)."""

    width: int = DEFAULT_WIDTH
    height: int = DEFAULT_HEIGHT
    azimuth: float = DEFAULT_AZIMUTH
    elevation: float = DEFAULT_ELEVATION
    fov: float = DEFAULT_FOV
    shadows: bool = True
    ao: int = 0
    samples: int = 1
    framing: str = DEFAULT_FRAMING

    def __post_init__(self) -> None:
        validate(self.width, self.height, self.azimuth, self.elevation, self.fov, self.ao)
        s = self.samples
        _check("samples", isinstance(s, int) and not isinstance(s, bool), s)
        _check("samples", 1 <= s <= MAX_SAMPLES, s)
        _check("framing", self.framing in FRAMINGS, self.framing)

    @property
    def rays(self) -> int:
        """Rays a render traces: ``width * height * samples * (1 + shadows + ao)``."""
        return self.width * self.height * self.samples * (1 + int(self.shadows) + self.ao)

    def quantized(self) -> View:
        """The view with its angles to 0.01 degree (the field of view kept in (0, 180))."""
        step = 10.0**-ANGLE_DECIMALS
        return replace(
            self,
            azimuth=round(self.azimuth, ANGLE_DECIMALS),
            elevation=round(self.elevation, ANGLE_DECIMALS),
            fov=min(max(round(self.fov, ANGLE_DECIMALS), step), 180.0 - step),
        )

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def default_samples(width: int, height: int, rays_per_sample: int, max_rays: int) -> int:
    """Anti-aliasing samples a pixel when a request names none: :data:`DEFAULT_SAMPLES`
    up to :data:`MODERATE_PIXELS` pixels, fewer (down to 1) where the render would trace
    more than ``max_rays`` rays (``rays_per_sample``: ``1 + shadows + ao``)."""
    pixels = width * height
    samples = DEFAULT_SAMPLES if pixels <= MODERATE_PIXELS else 1
    while samples > 1 and pixels * samples * rays_per_sample > max_rays:
        samples //= 2
    return samples
