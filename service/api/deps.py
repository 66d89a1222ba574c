"""Dependencies of the routes: the runtime, the clock's now, and the authenticated caller; and
the route class that parses request bodies as strict JSON."""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Coroutine
from typing import Annotated, Any

from fastapi import Depends, Header, HTTPException, Request, Response, status
from fastapi.routing import APIRoute

from service.api.schemas import Problem, ValidationProblem
from service.api.security import AuthLimiter, token_matches
from service.runtime import Runtime

#: the documented refusals of a route that needs the token (bodies: schemas.Problem)
AUTH_RESPONSES: dict[int | str, dict[str, Any]] = {
    401: {"description": "missing or wrong token"},
    403: {"description": "no token configured"},
    429: {"description": "a wrong token, after too many failed token checks from this address"},
}
#: the answer of a route with a body to one over ``security.MAX_BODY_BYTES``
TOO_LARGE: dict[int | str, dict[str, Any]] = {413: {"description": "the body is too large"}}


def problems(responses: dict[int | str, dict[str, Any]]) -> dict[int | str, dict[str, Any]]:
    """``responses`` with the Problem body on each (ValidationProblem on a 422)."""
    return {code: {"model": ValidationProblem if code == 422 else Problem, **spec}
            for code, spec in responses.items()}


def unprocessable(where: tuple[str, ...], message: str) -> HTTPException:
    """A 422 shaped like FastAPI's own validation errors, so one schema describes every 422."""
    return HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT,
                         [{"loc": list(where), "msg": message, "type": "value_error"}])


def get_runtime(request: Request) -> Runtime:
    runtime: Runtime = request.app.state.runtime
    return runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


def client_address(request: Request) -> str:
    """The TCP peer's address, or the client a trusted proxy names (see ``security``), cut at
    64 characters (a proxy passes on what it was sent)."""
    return request.client.host[:64] if request.client is not None else "unknown"


def require_token(
    request: Request,
    authorization: Annotated[str | None, Header()] = None,
) -> str:
    """The caller's address, if the bearer token is right; else 401, 403 or 429.

    A right token passes even from an address that failed too often; a wrong or missing one
    from such an address gets 429 (and is not counted again) until its failures are a minute
    old, else 401 (counted).
    """
    expected: str | None = request.app.state.token
    limiter: AuthLimiter = request.app.state.auth_limiter
    runtime: Runtime = request.app.state.runtime
    client = client_address(request)
    if expected is None:
        raise HTTPException(status.HTTP_403_FORBIDDEN,
                            "no API token is configured on this controller: changes of state are "
                            "refused (set ICNN_MPC_API_TOKEN or ICNN_MPC_API_TOKEN_FILE)")
    scheme, _, given = (authorization or "").partition(" ")
    if scheme.lower() == "bearer" and token_matches(given.strip(), expected):
        return client
    if limiter.blocked(client):
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS,
                            "too many failed token checks from this address; wait a minute",
                            headers={"Retry-After": "60"})
    limiter.failed(client)
    runtime.metrics.auth_failures.inc()
    raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing or wrong bearer token",
                        headers={"WWW-Authenticate": "Bearer"})


Caller = Annotated[str, Depends(require_token)]


class _NotJson(ValueError):
    pass


def _constant(name: str) -> float:
    raise _NotJson(f"{name} is not JSON")


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise _NotJson(f"{text[:20]} is not a finite number")
    return value


class StrictJsonRequest(Request):
    """A request whose JSON body is JSON as RFC 8259 defines it: ``NaN``, ``Infinity`` and
    ``-Infinity`` (which Python's parser takes) and numbers that overflow to infinity
    (``1e400``) are refused like any other malformed body (FastAPI's 422 of a decode error)."""

    async def json(self) -> Any:
        if not hasattr(self, "_json"):
            body = await self.body()
            try:
                self._json = json.loads(body, parse_constant=_constant, parse_float=_finite)
            except _NotJson as exc:
                raise json.JSONDecodeError(str(exc), "", 0) from None
        return self._json


class StrictJsonRoute(APIRoute):
    """The route class of every router with a request body (see :class:`StrictJsonRequest`)."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def strict(request: Request) -> Response:
            return await handler(StrictJsonRequest(request.scope, request.receive))

        return strict
