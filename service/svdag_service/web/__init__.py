"""The web pages: the dashboard (``GET /``) and the viewer (``GET /view/{id}``).

Static files only, in ``static/``: HTML, plain JavaScript modules, the viewer's GLSL
shader and CSS; no build step and no third-party code (the pages work with no internet).
:mod:`svdag_service.api.pages` serves them; :func:`asset` is all it needs from here.
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass
from importlib.resources import files

MEDIA_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".glsl": "text/plain; charset=utf-8",
}


@dataclass(frozen=True)
class Asset:
    """A static file: its bytes, media type and ETag (a strong one, of its content)."""

    body: bytes
    media_type: str
    etag: str


@functools.cache
def assets() -> dict[str, Asset]:
    """Every file of ``static/`` by name (read once, a few hundred kilobytes at most)."""
    found: dict[str, Asset] = {}
    for entry in files(__package__).joinpath("static").iterdir():
        suffix = "." + entry.name.rsplit(".", 1)[-1]
        if entry.is_file() and suffix in MEDIA_TYPES:
            body = entry.read_bytes()
            etag = '"' + hashlib.sha256(body).hexdigest()[:32] + '"'
            found[entry.name] = Asset(body, MEDIA_TYPES[suffix], etag)
    return found


def asset(name: str) -> Asset | None:
    """The static file ``name`` (a plain file name, no folders), or ``None``."""
    return assets().get(name)
