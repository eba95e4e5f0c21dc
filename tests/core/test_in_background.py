"""The brick pipeline's thread hand-over: order, errors and early stops."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import pytest

from svdag_service.builder.pipeline import in_background


def test_items_come_in_order() -> None:
    assert list(in_background(lambda: iter(range(100)), ahead=1)) == list(range(100))


def test_producer_errors_reach_the_consumer() -> None:
    def failing() -> Iterator[int]:
        yield 1
        raise ValueError("brick 2 is bad")

    got: list[int] = []
    items = in_background(failing, ahead=2)
    with pytest.raises(ValueError, match="brick 2 is bad"):
        got.extend(items)  # keeps what came before the error
    assert got == [1]


def test_closing_early_stops_the_producer() -> None:
    produced = []

    def endless() -> Iterator[int]:
        i = 0
        while True:
            produced.append(i)
            yield i
            i += 1

    before = threading.active_count()
    stream = in_background(endless, ahead=1)
    assert next(stream) == 0
    stream.close()
    assert threading.active_count() == before
    assert len(produced) <= 4
