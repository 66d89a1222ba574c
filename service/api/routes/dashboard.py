"""The dashboard: ``GET /`` and its static files, plus the comfort band it draws.

Everything the page needs comes from this service (one HTML page, one script and one style
sheet in ``service/api/static/``, package data; no library, no CDN), so it works on a gateway
without internet. The script polls ``GET /status`` and ``GET /history`` and draws inline SVG.
The page carries no secret: the API token for the override is typed in and kept in the tab's
``sessionStorage``. Its answers send a Content-Security-Policy that allows this origin only.
"""

from __future__ import annotations

from datetime import timedelta
from importlib import resources
from importlib.resources.abc import Traversable
from typing import Annotated

import numpy as np
from fastapi import APIRouter, HTTPException, Path, Query, Response, status
from pydantic import BaseModel, ConfigDict, Field

from service.api.deps import RuntimeDep, problems, unprocessable
from service.api.schemas import MAX_ROOM_CHARS, ApiTime

router = APIRouter(tags=["dashboard"])

STATIC = resources.files("service.api").joinpath("static")
CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml"}
SECURITY_HEADERS = {
    "Content-Security-Policy": (
        "default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; "
        "img-src 'self' data:; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"),
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-cache",
}
#: the band is sampled this often; the comfort band's day and night bounds are whole minutes
BAND_STEP_S = 300
MAX_BAND_SPAN = timedelta(days=8)


class ComfortBandSeries(BaseModel):
    """A room's comfort band over a time range, sampled every ``step_s`` (hold each value)."""

    model_config = ConfigDict(extra="forbid")

    room: str
    timezone: str
    step_s: int
    time_s: list[int] = Field(description="UTC epoch seconds, simulated time base")
    lower_c: list[float]
    upper_c: list[float]


def _file(name: str) -> Traversable | None:
    """The static file ``name`` if it is one of the directory's files (no paths, no dot files)."""
    if "/" in name or "\\" in name or name.startswith("."):
        return None
    candidate = STATIC.joinpath(name)
    return candidate if candidate.is_file() else None


def _serve(name: str) -> Response:
    found = _file(name)
    suffix = name[name.rfind("."):] if "." in name else ""
    if found is None or suffix not in CONTENT_TYPES:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no static file {name!r}")
    return Response(found.read_bytes(), media_type=CONTENT_TYPES[suffix],
                    headers=SECURITY_HEADERS)


@router.get("/", response_class=Response, include_in_schema=False)
def index() -> Response:
    """The dashboard page."""
    return _serve("index.html")


@router.get("/static/{name}", response_class=Response, include_in_schema=False)
def static_file(name: Annotated[str, Path(max_length=64)]) -> Response:
    return _serve(name)


@router.get("/dashboard/band", response_model=ComfortBandSeries,
            responses=problems({404: {"description": "no such room"},
                                422: {"description": "bad range"}}))
def band(
    runtime: RuntimeDep,
    room: Annotated[str, Query(description="room name", max_length=MAX_ROOM_CHARS)],
    since: Annotated[ApiTime, Query(description="ISO 8601 with a UTC offset or Z")],
    until: Annotated[ApiTime, Query(description="ISO 8601 with a UTC offset or Z")],
) -> ComfortBandSeries:
    """The comfort band the room's controller uses (the same object as its MPC and thermostat),
    so that the page need not know the day and night rules or the site's daylight saving time.
    since and until lie in the range of ``schemas.ApiTime``, at most 8 days apart."""
    controller = runtime.rooms.get(room)
    if controller is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no room {room!r}")
    if not since <= until or until - since > MAX_BAND_SPAN:
        raise unprocessable(("query", "since"),
                            f"need since <= until and at most {MAX_BAND_SPAN.days} days between")
    start = int(since.timestamp()) // BAND_STEP_S * BAND_STEP_S
    times = np.arange(start, int(until.timestamp()) + BAND_STEP_S, BAND_STEP_S, dtype=np.int64)
    comfort = controller.band
    lower, upper = comfort.bounds(times)
    return ComfortBandSeries(room=room, timezone=comfort.timezone, step_s=BAND_STEP_S,
                             time_s=times.tolist(), lower_c=lower.tolist(),
                             upper_c=upper.tolist())
