"""The state of every room: mode and why, signals and their ages, the last plan, next cycle."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from service.api.deps import RuntimeDep, sim_datetime
from service.api.schemas import (
    CommandPublic,
    EnergyToday,
    OverridePublic,
    RoomStatus,
    StatusPublic,
)

router = APIRouter(tags=["status"])


def room_status(raw: dict[str, Any]) -> RoomStatus:
    o, c, e = raw["override"], raw["last_command"], raw["energy_today"]
    return RoomStatus(
        room=raw["room"], mode=raw["mode"], reason=raw["reason"], degraded=raw["degraded"],
        supply_mode=raw["supply_mode"], model_loaded=raw["model_loaded"],
        override=None if o is None else OverridePublic(
            room=o["room"], since=sim_datetime(o["since_s"]), until=sim_datetime(o["until_s"]),
            reason=o["reason"], actor=o["actor"]),
        signals=raw["signals"], plan=raw["plan"],
        last_command=None if c is None else CommandPublic(
            ts=sim_datetime(c["time_s"]), duty=c["duty"], mode=c["mode"],
            period_s=c["period_s"], seq=c["seq"], valid_until=sim_datetime(c["valid_until_s"]),
            queued=c["queued"]),
        last_cycle=sim_datetime(raw["last_cycle_s"]), next_cycle=sim_datetime(raw["next_cycle_s"]),
        energy_today=EnergyToday(
            since=sim_datetime(e["since_s"]), until=sim_datetime(e["until_s"]),
            cooling_kwh=e["cooling_kwh"], heating_kwh=e["heating_kwh"], periods=e["periods"]),
        store_error=raw["store_error"], topics=raw["topics"],
    )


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
        rooms={name: room_status(room.status(now, nxt)) for name, room in runtime.rooms.items()},
    )
