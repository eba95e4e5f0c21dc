"""Renew a job's lease from a thread while the worker blocks on one long step.

Between the builder's last progress message and the job's completion the worker does
work that can outlast a lease on a large DAG: receiving the file from the child (hundreds
of megabytes at depth 15) and checking, hashing and syncing it into the store. No tick of
the build loop runs then, so :func:`lease_kept` renews the lease beside it.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

Renew = Callable[[], bool]
"""``renew() -> bool``: renew the lease once; ``False`` once it is lost."""


@dataclass
class KeptLease:
    """What :func:`lease_kept` saw: ``lost`` once a renewal was refused."""

    renewals: int = 0
    lost: bool = False
    _stop: threading.Event = field(default_factory=threading.Event, repr=False)


@contextmanager
def lease_kept(renew: Renew, every_seconds: float) -> Iterator[KeptLease]:
    """Call ``renew`` every ``every_seconds`` until the block ends (or a renewal fails).

    The block is not interrupted when the lease is lost: it checks ``lost`` afterwards.
    """
    kept = KeptLease()

    def loop() -> None:
        while not kept._stop.wait(every_seconds):
            if not renew():
                kept.lost = True
                return
            kept.renewals += 1

    thread = threading.Thread(target=loop, name="svdag-lease", daemon=True)
    thread.start()
    try:
        yield kept
    finally:
        kept._stop.set()
        thread.join()
