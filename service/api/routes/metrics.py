"""Prometheus metrics and the model reload."""

from __future__ import annotations

from fastapi import APIRouter, Response

from service.api.deps import AUTH_RESPONSES, Caller, RuntimeDep, problems
from service.api.schemas import ReloadResult

router = APIRouter(tags=["operations"])


@router.get("/metrics", response_class=Response,
            responses={200: {"content": {"text/plain": {}}, "description": "Prometheus text"}})
def metrics(runtime: RuntimeDep) -> Response:
    return Response(runtime.metrics.render(),
                    media_type="text/plain; version=0.0.4; charset=utf-8")


@router.post("/reload", response_model=ReloadResult, responses=problems(AUTH_RESPONSES))
def reload(runtime: RuntimeDep, caller: Caller) -> ReloadResult:
    """Load the configured model artifacts again; each is checked before it replaces the old."""
    return ReloadResult(rooms=runtime.reload_models())
