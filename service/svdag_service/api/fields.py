"""Strict parsing of the text a client sends (form fields, headers) and safe echoes of it.

Python's own ``int`` and ``float`` take far more than a client should send: ``1_7``,
``+5``, `` 9 ``, Unicode digits, ``nan``, ``infinity`` and numbers of thousands of
digits. Everything here takes plain ASCII decimal numbers of bounded length only.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping

ECHO_CHARS = 40
_INT = re.compile(r"[0-9]{1,19}")
_SIGNED_FLOAT = re.compile(
    r"[+-]?(?:[0-9]{1,40}(?:\.[0-9]{0,40})?|\.[0-9]{1,40})(?:[eE][+-]?[0-9]{1,3})?"
)


def echo(text: str, limit: int = ECHO_CHARS) -> str:
    """``text`` quoted for a message, cut to ``limit`` characters (an ellipsis marks a cut)."""
    return repr(text if len(text) <= limit else text[:limit] + "…")


def parse_int(text: str) -> int | None:
    """``text`` as a non-negative decimal integer of at most 19 digits, else ``None``."""
    return int(text) if _INT.fullmatch(text) else None


def parse_float(text: str) -> float | None:
    """``text`` as a finite decimal number (optional sign, fraction, exponent), else ``None``."""
    if not _SIGNED_FLOAT.fullmatch(text):
        return None
    value = float(text)
    return value if value not in (float("inf"), float("-inf")) else None


def content_length(header: str | None) -> int | None:
    """A ``Content-Length`` value, or ``None`` when absent or malformed."""
    return None if header is None else parse_int(header.strip())


def loose_query(
    query: Mapping[str, str], integers: Iterable[str] = (), numbers: Iterable[str] = ()
) -> str | None:
    """Why the query is refused, or ``None``: FastAPI's parsing takes ``1_0``, ``+5``,
    `` 10`` and ``10.0`` for integers (``1_0`` for numbers too); here each of ``integers``
    must be plain ASCII decimal digits and each of ``numbers`` a decimal number."""
    for names, parse, kind in (
        (integers, parse_int, "an integer"),
        (numbers, parse_float, "a number"),
    ):
        for name in names:
            text = query.get(name)
            if text is not None and parse(text) is None:
                return f"{name} must be {kind} in plain decimal digits, not {echo(text)}"
    return None
