"""Liveness and readiness."""

from __future__ import annotations

import time

from fastapi import APIRouter, Response, status

from service.api.deps import RuntimeDep
from service.api.schemas import Health
from service.status import Ready

router = APIRouter(tags=["health"])


@router.get("/health", response_model=Health)
def health(runtime: RuntimeDep) -> Health:
    """The process is alive and answering."""
    return Health(status="ok", uptime_s=round(time.time() - runtime.started_wall_s, 3))


@router.get("/ready", response_model=Ready, responses={503: {"model": Ready}})
def ready(runtime: RuntimeDep, response: Response) -> Ready:
    """Broker connected, models loaded, store writable and recording; 503 otherwise."""
    result = runtime.ready()
    if not result.ready:
        response.status_code = status.HTTP_503_SERVICE_UNAVAILABLE
    return result
