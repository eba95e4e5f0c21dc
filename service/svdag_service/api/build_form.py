"""The build options of ``POST /build`` beyond depth and bounds: parsed, checked, canonical.

Each option is a form field of plain text. An option left at its default adds nothing
to the job's canonical options, so the content address of a build that does not use it
is the one it had before the option existed.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from svdag_service.api.fields import echo, parse_int
from svdag_service.api.problems import Problem

MAX_COLOR_ERROR = 255
"""``color_error`` is a per-channel bound on 8-bit colours: 0 (lossless) .. 255."""

ENCODINGS = ("svdag", "ssvdag")
"""``encoding``: the plain layout (the default) or the SSVDAG encoding (docs/format.md)."""

OPTION_FIELDS = ("colors", "color_error", "encoding")
"""The form fields this module reads."""

FORM_PROPERTIES: dict[str, Any] = {
    "colors": {
        "type": "boolean",
        "default": False,
        "description": "keep the mesh's colours (textures, vertex and material colours): "
        "one 8-bit sRGB colour per voxel, stored compressed in the file (format version 2)",
    },
    "color_error": {
        "type": "integer",
        "minimum": 0,
        "maximum": MAX_COLOR_ERROR,
        "default": 0,
        "description": "with colors=true: every channel of every stored colour is within "
        "this of the sampled 8-bit colour (0: lossless)",
    },
    "encoding": {
        "type": "string",
        "enum": list(ENCODINGS),
        "default": "svdag",
        "description": "the file's payload: svdag, the plain DAG; ssvdag, the DAG minimal "
        "under the 8 mirrors of the cube with 16/32-bit pointers (about half the bytes; "
        "format version 2, docs/format.md 'The ssvdag encoding'); combines with colors",
    },
}

_TRUE = ("true", "1", "yes", "on")
_FALSE = ("false", "0", "no", "off", "")


def parse_flag(name: str, text: str | None) -> bool:
    """A boolean form field: true/1/yes/on or false/0/no/off (any case); absent: false."""
    if text is None:
        return False
    value = text.strip().lower()
    if value in _TRUE:
        return True
    if value in _FALSE:
        return False
    raise Problem(422, f"{name} must be true or false, not {echo(text)}")


def parse_build_options(fields: Mapping[str, str]) -> dict[str, Any]:
    """The canonical options of the form's fields beyond depth and bounds: colours
    (:func:`parse_color_options`) and encoding (:func:`parse_encoding`)."""
    return {**parse_color_options(fields), **parse_encoding(fields)}


def parse_encoding(fields: Mapping[str, str]) -> dict[str, Any]:
    """``{"encoding": "ssvdag"}`` for the SSVDAG encoding; ``{}`` for the plain one (absent,
    empty or ``svdag``: the content address of a plain build is unchanged)."""
    text = fields.get("encoding")
    value = "" if text is None else text.strip().lower()
    if value in ("", ENCODINGS[0]):
        return {}
    if value not in ENCODINGS:
        raise Problem(
            422, f"encoding must be one of {', '.join(ENCODINGS)}, not {echo(text or '')}"
        )
    return {"encoding": value}


def parse_color_options(fields: Mapping[str, str]) -> dict[str, Any]:
    """``{"colors": True, "color_error": E}`` when colours are asked for, else ``{}``."""
    colors = parse_flag("colors", fields.get("colors"))
    text = fields.get("color_error")
    if not colors:
        if text not in (None, ""):
            raise Problem(422, "color_error needs colors=true")
        return {}
    error = 0 if text in (None, "") else parse_int(text)
    if error is None or error > MAX_COLOR_ERROR:
        raise Problem(
            422, f"color_error must be an integer 0..{MAX_COLOR_ERROR}, not {echo(text or '')}"
        )
    return {"colors": True, "color_error": error}
