"""HTTP conditional and range requests: ``If-None-Match`` and a single ``Range``."""

from __future__ import annotations

import re
from typing import Literal


def etag_matches(if_none_match: str, etag: str) -> bool:
    """Weak comparison of an ``If-None-Match`` list with ``etag`` (RFC 9110 13.1.2)."""
    if if_none_match.strip() == "*":
        return True
    opaque = etag.removeprefix("W/")
    return any(tag.strip().removeprefix("W/") == opaque for tag in if_none_match.split(","))


# RFC 9110 14.1.1: one int-range or suffix-range of ASCII digits (several ranges: ignored).
_RANGE = re.compile(r"[Bb][Yy][Tt][Ee][Ss]=([0-9]{0,19})-([0-9]{0,19})")


def parse_range(header: str, size: int) -> tuple[int, int] | Literal[False] | None:
    """A single ``bytes=`` range as ``(first, last)`` inclusive.

    Returns ``None`` for a header to ignore (not bytes, several ranges, malformed),
    ``False`` when it cannot be satisfied.
    """
    match = _RANGE.fullmatch(header)
    if match is None:
        return None
    first_text, last_text = match.group(1), match.group(2)
    if first_text == "":
        if last_text == "":
            return None
        suffix = int(last_text)
        if suffix == 0:
            return False
        return max(0, size - suffix), size - 1
    first = int(first_text)
    if last_text and int(last_text) < first:
        return None  # invalid: ignored (RFC 9110 14.1.1)
    if first >= size:
        return False
    last = int(last_text) if last_text else size - 1
    return first, min(last, size - 1)
