"""The state of every room: mode and why, signals and their ages, the last plan, next cycle."""

from __future__ import annotations

from fastapi import APIRouter

from service.api.deps import RuntimeDep
from service.api.schemas import StatusPublic
from service.status import sim_datetime

router = APIRouter(tags=["status"])


@router.get("/status", response_model=StatusPublic)
def status(runtime: RuntimeDep) -> StatusPublic:
    now = runtime.clock.now_s()
    nxt = runtime.next_cycle_s()
    return StatusPublic(
        site=runtime.settings.site,
        timezone=runtime.settings.timezone,
        now=sim_datetime(now),
        broker_connected=runtime.link is not None and runtime.link.connected,
        reload_error=runtime.reload_error,
        rooms={name: room.status(now, nxt) for name, room in runtime.rooms.items()},
    )
