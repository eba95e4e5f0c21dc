"""schemathesis hooks for svdag's API (loaded by ``hooks =`` in the run's config).

The rays endpoint takes ``application/x-npy`` bodies, which schemathesis cannot write
on its own: a generated body (bytes, or anything else) is sent as it is.
"""

from __future__ import annotations

from typing import Any

import schemathesis


@schemathesis.serializer("application/x-npy")
def npy_body(context: schemathesis.SerializationContext, value: Any) -> bytes:
    return value if isinstance(value, bytes) else str(value).encode()
