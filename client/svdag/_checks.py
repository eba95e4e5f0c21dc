"""The readers' checks of a ``.svdag`` header: a failed check is a :class:`FormatError`.

May import: :mod:`svdag.exceptions` only.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from svdag.exceptions import FormatError


def need(cond: bool, message: str) -> None:
    """Raise ``FormatError(message)`` unless ``cond``."""
    if not cond:
        raise FormatError(message)


def is_int(value: Any) -> bool:
    """True for a JSON integer (``True``/``False`` are not numbers)."""
    return isinstance(value, int) and not isinstance(value, bool)


def int_field(obj: Mapping[str, Any], key: str, where: str) -> int:
    """``obj[key]``, which must be a JSON integer; ``where`` starts the message."""
    value = obj.get(key)
    need(is_int(value), f"{where}: {key!r} must be an integer")
    return int(value)  # type: ignore[arg-type]
