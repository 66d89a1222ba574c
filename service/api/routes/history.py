"""A room's readings (the 20-minute grid) and decisions over a time range."""

from __future__ import annotations

import math
from datetime import timedelta
from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, status

from service.api.deps import RuntimeDep, problems, unprocessable
from service.api.schemas import (
    MAX_ROOM_CHARS,
    ApiTime,
    HistoryDecision,
    HistoryPublic,
    HistoryReading,
)
from service.status import sim_datetime
from service.store import StoreError

router = APIRouter(tags=["history"])
MAX_SPAN = timedelta(days=31)


def _opt(x: float) -> float | None:
    return x if math.isfinite(x) else None


@router.get("/history", response_model=HistoryPublic,
            responses=problems({404: {"description": "no such room"},
                                422: {"description": "bad range"},
                                503: {"description": "the store failed"}}))
def history(
    runtime: RuntimeDep,
    room: Annotated[str, Query(description="room name", max_length=MAX_ROOM_CHARS)],
    since: Annotated[ApiTime | None, Query(description="ISO 8601 with a UTC offset or Z; "
                                           "default: 24 h before until")] = None,
    until: Annotated[ApiTime | None, Query(description="ISO 8601 with a UTC offset or Z; "
                                           "default: now")] = None,
) -> HistoryPublic:
    """Readings and decisions from since to until, at most 31 days apart (both in the range
    of ``schemas.ApiTime``)."""
    if room not in runtime.rooms:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no room {room!r}")
    end = until or sim_datetime(runtime.clock.now_s())
    assert end is not None
    start = since or end - timedelta(hours=24)
    if not start <= end or end - start > MAX_SPAN:
        raise unprocessable(("query", "since"),
                            f"need since <= until and at most {MAX_SPAN.days} days between")
    try:
        s, e = int(start.timestamp()), int(end.timestamp())
        rows = runtime.store.readings(room, s, e)
        decisions = runtime.store.decisions(room, s, e)
    except StoreError as exc:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, f"store: {exc}") from None
    return HistoryPublic(
        room=room, since=start, until=end,
        readings=[HistoryReading(
            ts=sim_datetime(r.time_s), room_temperature=_opt(r.room_temperature),
            neighbor_temperature=_opt(r.neighbor_temperature),
            ambient_temperature=_opt(r.ambient_temperature),
            solar_irradiance=_opt(r.solar_irradiance), heat_energy=_opt(r.heat_energy))
            for r in rows],
        decisions=[HistoryDecision(
            ts=sim_datetime(d.time_s), mode=d.mode, kind=d.kind, reason=d.reason, duty=d.duty,
            seq=d.seq, solver=d.solver, status=d.status, solve_time_ms=d.solve_time_ms,
            degraded=d.degraded, plan=d.plan) for d in decisions],
    )
