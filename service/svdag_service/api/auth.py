"""Who is calling: ``Authorization: Bearer KEY`` checked against the key file, scopes,
and request rates (the HTTP face of :mod:`svdag_service.access`).

With no key in the key file the API is open (``svdag serve`` allows that only on a
loopback host): every caller may do everything, and rates count per client address.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from svdag_service.access.keys import ApiKey, KeyFileError, Scope
from svdag_service.access.ratelimit import RateLimiter
from svdag_service.api.deps import ServicesDep
from svdag_service.api.problems import Problem

REALM = 'Bearer realm="svdag"'
_bearer = HTTPBearer(
    auto_error=False,
    description="an API key from `svdag keys add`; needed when the service has keys",
)


@dataclass(frozen=True)
class Caller:
    """The caller of one request.

    Attributes:
        key: its API key; ``None`` when the API is open (no keys configured).
        address: the client's address (rates of an open API count per address).
    """

    key: ApiKey | None
    address: str

    @property
    def owner(self) -> str | None:
        """The name jobs and DAGs record as their owner (``None`` on an open API)."""
        return self.key.name if self.key is not None else None

    @property
    def identity(self) -> str:
        return f"key:{self.key.name}" if self.key is not None else f"address:{self.address}"

    @property
    def is_admin(self) -> bool:
        return self.key is None or self.key.allows(Scope.ADMIN)

    def allows(self, scope: Scope) -> bool:
        return self.key is None or self.key.allows(scope)


def authenticate(
    request: Request,
    services: ServicesDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> Caller:
    """The request's :class:`Caller`.

    Raises:
        Problem: 401 no or an unknown key while keys are configured; 503 the key file
            cannot be read.
    """
    address = request.client.host if request.client else "unknown"
    try:
        keys = services.keys
        if not keys.configured():
            return Caller(None, address)
        if credentials is None:
            raise Problem(
                401,
                "this service needs an API key: send `Authorization: Bearer KEY` "
                "(an operator creates one with `svdag keys add`)",
                headers={"WWW-Authenticate": REALM},
            )
        key = keys.lookup(credentials.credentials)
    except KeyFileError:
        raise Problem(503, "the service's API key file cannot be read; tell its operator") from None
    if key is None:
        raise Problem(
            401,
            "the API key is unknown or revoked",
            headers={"WWW-Authenticate": f'{REALM}, error="invalid_token"'},
        )
    return Caller(key, address)


CallerDep = Annotated[Caller, Depends(authenticate)]


def require(scope: Scope) -> Callable[[Caller], Caller]:
    """A dependency: the caller, who must hold ``scope`` (else 403)."""

    def check(caller: CallerDep) -> Caller:
        if not caller.allows(scope):
            raise Problem(
                403,
                f"the API key {caller.owner!r} lacks the {scope.value!r} scope",
                headers={
                    "WWW-Authenticate": f'{REALM}, error="insufficient_scope", scope="{scope}"'
                },
            )
        return caller

    return check


Reader = Annotated[Caller, Depends(require(Scope.READ))]
Builder = Annotated[Caller, Depends(require(Scope.BUILD))]


def rate_limited(group: str) -> Callable[..., None]:
    """A dependency that takes one request of ``group`` (``build``, ``rays``, ``render``)
    from the caller's allowance (429 with ``Retry-After`` when it is spent)."""

    def take(caller: CallerDep, services: ServicesDep) -> None:
        limiter: RateLimiter = services.rates[group]
        wait = limiter.take(caller.identity)
        if wait is not None:
            setting = f"SVDAG_RATE_{group.upper()}"
            raise Problem(
                429,
                f"too many {group} requests: at most {limiter.per_minute} a minute per "
                f"{'key' if caller.key else 'client address'} ({setting}); retry in "
                f"{wait:.0f} s",
                headers={"Retry-After": f"{wait:.0f}"},
            )

    return take


def docs_dependencies(public: bool) -> list[Any]:
    """The dependencies of /docs, /openapi.json and /metrics: none when public, else a key
    with the read scope."""
    return [] if public else [Depends(require(Scope.READ))]
