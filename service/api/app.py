"""The FastAPI application around a :class:`~service.runtime.Runtime`.

The runtime is built and checked before the app (``serve`` does it, so a bad setting is one line);
the app's lifespan starts and stops it and keeps it on ``app.state``.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from service.api.routes import dashboard, docs, health, history, metrics, rooms, status
from service.api.security import AuthLimiter
from service.runtime import Runtime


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
    for module in (health, status, rooms, history, metrics, dashboard, docs):
        app.include_router(module.router)
    return app
