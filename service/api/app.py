"""The FastAPI application around a :class:`~service.runtime.Runtime`.

The runtime is built and checked before the app (``serve`` does it, so a bad setting is one line);
the app's lifespan starts and stops it and keeps it on ``app.state``.

Every refusal has a short body: a body over ``security.MAX_BODY_BYTES`` is a 413 before any
route reads it, a 422 names where and what is wrong but never echoes the input, and an error
no route foresaw is a 500 whose body says nothing more (the server logs its traceback once).
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from service.api.routes import (
    dashboard,
    docs,
    health,
    history,
    metrics,
    models,
    rooms,
    status,
)
from service.api.security import AuthLimiter, BodyLimit
from service.runtime import Runtime

#: the most errors, and the longest message and location part, a 422 shows
MAX_ERRORS = 10
MAX_MESSAGE_CHARS = 200
MAX_LOC_CHARS = 64


def create_app(runtime: Runtime, *, manage: bool = True) -> FastAPI:
    """The API of ``runtime``; with ``manage`` the lifespan starts and stops it."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if manage:
            runtime.start()
        try:
            yield
        finally:
            if manage:
                runtime.stop()

    # FastAPI's /docs and /redoc load their scripts from a CDN: off, replaced by routes/docs.py
    app = FastAPI(title="icnn-mpc", version="0.1.0", lifespan=lifespan,
                  docs_url=None, redoc_url=None,
                  description="Supervisory building MPC with input convex neural networks: "
                  "status, override, history, metrics; the dashboard at /.")
    app.state.runtime = runtime
    app.state.token = runtime.settings.token()
    app.state.auth_limiter = AuthLimiter(runtime.settings.api.max_auth_failures_per_minute)
    app.add_middleware(BodyLimit)
    app.add_exception_handler(RequestValidationError, _invalid)
    app.add_exception_handler(Exception, _internal_error)
    for module in (health, status, rooms, models, history, metrics, dashboard, docs):
        app.include_router(module.router)
    return app


def _short(part: Any) -> str | int:
    return part if isinstance(part, int) else str(part)[:MAX_LOC_CHARS]


def _message(error: dict[str, Any]) -> str:
    """pydantic's message; for a body that is not JSON, with what the parser found (never the
    body itself)."""
    message = str(error.get("msg", ""))
    reason = (error.get("ctx") or {}).get("error")
    return f"{message}: {reason}" if error.get("type") == "json_invalid" and reason else message


async def _invalid(request: Request, exc: Exception) -> JSONResponse:
    """422 in FastAPI's shape with each error's ``loc``, ``msg`` and ``type`` only: the input
    (up to the body limit, or a value JSON cannot carry) is never echoed."""
    assert isinstance(exc, RequestValidationError)
    errors = [{"loc": [_short(p) for p in e.get("loc", ())],
               "msg": _message(e)[:MAX_MESSAGE_CHARS], "type": str(e.get("type", ""))}
              for e in exc.errors()[:MAX_ERRORS]]
    return JSONResponse({"detail": errors}, status_code=422)


async def _internal_error(request: Request, exc: Exception) -> JSONResponse:
    """The last line of defence: 500 with a body that names nothing of the failure."""
    return JSONResponse({"detail": "internal error"}, status_code=500)
