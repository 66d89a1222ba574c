"""Dependencies of the routes: the runtime, the clock's now, and the authenticated caller."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Any

from fastapi import Depends, Header, HTTPException, Request, status

from service.api.schemas import Problem
from service.api.security import AuthLimiter, token_matches
from service.runtime import Runtime

#: the documented refusals of a route that needs the token (bodies: schemas.Problem)
AUTH_RESPONSES: dict[int | str, dict[str, Any]] = {
    401: {"description": "missing or wrong token"},
    403: {"description": "no token configured"},
    429: {"description": "too many failed token checks from this address"},
}


def problems(responses: dict[int | str, dict[str, Any]]) -> dict[int | str, dict[str, Any]]:
    """``responses`` with the Problem body on each (422 keeps FastAPI's validation body)."""
    return {code: (spec if code == 422 else {"model": Problem, **spec})
            for code, spec in responses.items()}


def unprocessable(where: tuple[str, ...], message: str) -> HTTPException:
    """A 422 shaped like FastAPI's own validation errors, so one schema describes every 422."""
    return HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT,
                         [{"loc": list(where), "msg": message, "type": "value_error"}])


def get_runtime(request: Request) -> Runtime:
    runtime: Runtime = request.app.state.runtime
    return runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


def sim_datetime(time_s: float | None) -> datetime | None:
    return None if time_s is None else datetime.fromtimestamp(time_s, tz=UTC)


def client_address(request: Request) -> str:
    return request.client.host if request.client is not None else "unknown"


def require_token(
    request: Request,
    authorization: Annotated[str | None, Header()] = None,
) -> str:
    """The caller's address, if the bearer token is right; else 401, 403 or 429."""
    expected: str | None = request.app.state.token
    limiter: AuthLimiter = request.app.state.auth_limiter
    runtime: Runtime = request.app.state.runtime
    client = client_address(request)
    if expected is None:
        raise HTTPException(status.HTTP_403_FORBIDDEN,
                            "no API token is configured on this controller: changes of state are "
                            "refused (set ICNN_MPC_API_TOKEN or ICNN_MPC_API_TOKEN_FILE)")
    if limiter.blocked(client):
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS,
                            "too many failed token checks from this address; wait a minute",
                            headers={"Retry-After": "60"})
    scheme, _, given = (authorization or "").partition(" ")
    if scheme.lower() != "bearer" or not token_matches(given.strip(), expected):
        limiter.failed(client)
        runtime.metrics.auth_failures.inc()
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing or wrong bearer token",
                            headers={"WWW-Authenticate": "Bearer"})
    return client


Caller = Annotated[str, Depends(require_token)]
