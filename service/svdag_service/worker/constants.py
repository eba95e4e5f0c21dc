"""The worker's tunables that no operator sets: intervals, back-off, the warm-up build.

What an operator sets (the lease, the time limit, the builder's start-up limit, the test
rays) is in :class:`~svdag_service.settings.Settings`; the intervals here are derived
from the lease where they must follow it. Durations are in seconds.
"""

from __future__ import annotations

HEARTBEAT_MIN_SECONDS = 0.05
"""Shortest interval between lease renewals, however short the lease."""
HEARTBEAT_MAX_SECONDS = 1.0
"""Longest interval between lease renewals: a job cancelled (its heartbeat refused)
stops building within about this long."""
MAINTENANCE_MAX_SECONDS = 5.0
"""Longest interval between two rounds of the maintenance thread (worker seen, reap)."""
LEASE_SHARE = 4
"""Renewals (and maintenance rounds) per lease at least: a lease survives missed ones."""

STALE_AFTER_MIN_SECONDS = 60.0
"""A queued job without a queue message for this long (at least) is enqueued again."""
STALE_AFTER_LEASES = 4
"""... or for this many leases, if longer."""

START_BACKOFF_SECONDS = 1.0
"""Wait after a builder child failed to start, doubled on each failure in a row ..."""
START_BACKOFF_MAX_SECONDS = 60.0
# How long a stopping worker waits for its consumer's thread to give its job back (the
# build is abandoned at the next heartbeat tick, HEARTBEAT_MAX_SECONDS at most).
SHUTDOWN_WAIT_SECONDS = 10.0
"""... up to this long."""
CHILD_JOIN_SECONDS = 5.0
"""How long to wait for a killed (or exited) builder child to be reaped."""

PROGRESS_EVERY_SECONDS = 0.2
"""Shortest interval between two progress messages of one stage from the builder child."""
BUILD_SHARE = 0.9
"""Share of a job's progress the build takes when test rays follow it."""
TEST_RAY_SEED = 0
"""Seed of the test rays traced through each new DAG (the same rays for each build)."""

WARMUP_OBJ = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
"""The builder child's warm-up mesh (one triangle): loads the OpenCL programs."""
WARMUP_DEPTH = 2
WARMUP_TEST_RAYS = 64
"""Test rays of the warm-up build (loads the tracer's program and Embree) ..."""
WARMUP_TEST_RAY_SAMPLE = 8
"""... and how many of them are checked against its triangle."""


def heartbeat_seconds(lease_seconds: float) -> float:
    """Seconds between lease renewals while a job builds (or its builder starts)."""
    return max(HEARTBEAT_MIN_SECONDS, min(lease_seconds / LEASE_SHARE, HEARTBEAT_MAX_SECONDS))


def maintenance_seconds(lease_seconds: float) -> float:
    """Seconds between rounds of the maintenance thread."""
    return max(HEARTBEAT_MIN_SECONDS, min(lease_seconds / LEASE_SHARE, MAINTENANCE_MAX_SECONDS))


def stale_after(lease_seconds: float) -> float:
    """Seconds a queued job may go without a queue message before it is enqueued again."""
    return max(STALE_AFTER_MIN_SECONDS, STALE_AFTER_LEASES * lease_seconds)
