"""The refusals of :mod:`svdag_service.operations`; each message says what to do."""

from __future__ import annotations


class OperationError(Exception):
    """An operation refused; ``str()`` is the message for the caller."""


class NotFound(OperationError):
    """No such job or DAG (or none the caller may see)."""


class NotAllowed(OperationError):
    """The caller does not own it and is not an admin."""


class Conflict(OperationError):
    """It is in a state that does not allow this (finished, or being served)."""


class TooManyJobs(OperationError):
    """The key has as many jobs queued or running as it may (retry later)."""


class QuotaExceeded(OperationError):
    """The key owns as many bytes of stored DAGs as it may."""
