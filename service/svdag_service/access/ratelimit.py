"""Request rates per caller: one token bucket per (endpoint group, caller).

A bucket holds up to ``per_minute`` tokens and gains ``per_minute / 60`` a second; a
request takes one, or is refused with the seconds until one is there. Buckets live
in the API process (each process of ``--api-processes N`` counts on its own) and at
most ``max_callers`` of them are kept, the least recently used dropped first, so that
callers from many addresses cannot grow the table without bound.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable

MAX_CALLERS = 10_000


class RateLimiter:
    """Token buckets of one endpoint group.

    Args:
        per_minute: the sustained rate and the burst; 0 turns the limit off.
        clock: seconds, monotonic (for tests).
    """

    def __init__(
        self,
        per_minute: int,
        max_callers: int = MAX_CALLERS,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.per_minute = per_minute
        self.max_callers = max_callers
        self._clock = clock
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()
        self._lock = threading.Lock()

    def take(self, caller: str) -> float | None:
        """Take a token for ``caller``: ``None`` when allowed, else seconds to wait (> 0)."""
        if self.per_minute <= 0:
            return None
        rate = self.per_minute / 60.0
        with self._lock:
            now = self._clock()
            tokens, last = self._buckets.pop(caller, (float(self.per_minute), now))
            tokens = min(float(self.per_minute), tokens + (now - last) * rate)
            allowed = tokens >= 1.0
            if allowed:
                tokens -= 1.0
            self._buckets[caller] = (tokens, now)
            while len(self._buckets) > self.max_callers:
                self._buckets.popitem(last=False)
        return None if allowed else max(1.0, math.ceil((1.0 - tokens) / rate))
