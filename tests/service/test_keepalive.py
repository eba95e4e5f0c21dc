"""The lease kept alive from a thread while the worker blocks (worker/keepalive.py)."""

from __future__ import annotations

import threading

from svdag_service.worker.keepalive import lease_kept


def test_renews_until_the_block_ends() -> None:
    third = threading.Event()
    calls: list[int] = []

    def renew() -> bool:
        calls.append(1)
        if len(calls) == 3:
            third.set()
        return True

    with lease_kept(renew, 0.01) as kept:
        assert third.wait(60), "no renewals while the block ran"
    count = len(calls)
    assert kept.renewals == count >= 3
    assert not kept.lost
    third.wait(0.05)
    assert len(calls) == count  # none after the block


def test_a_refused_renewal_marks_the_lease_lost_and_stops() -> None:
    refused = threading.Event()

    def renew() -> bool:
        refused.set()
        return False

    with lease_kept(renew, 0.01) as kept:
        assert refused.wait(60)
    assert kept.lost
    assert kept.renewals == 0
