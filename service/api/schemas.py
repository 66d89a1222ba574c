"""Request and response schemas of the REST API (one family per entity)."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class _Schema(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Problem(_Schema):
    """The body of a refusal (401, 403, 404, 429, 503, and 400 for a body that is not JSON)."""

    detail: str


class Health(_Schema):
    status: str
    uptime_s: float


class Ready(_Schema):
    ready: bool
    broker_connected: bool
    models_loaded: bool
    store_writable: bool


class SignalPublic(_Schema):
    value: float | None
    age_s: float | None = Field(description="age of the latest reading, simulated seconds")
    max_age_s: float
    fresh: bool


class OverridePublic(_Schema):
    room: str
    since: datetime
    until: datetime | None
    reason: str
    actor: str = Field(description="the client address that set it")


class CommandPublic(_Schema):
    ts: datetime
    duty: float
    mode: str
    period_s: int
    seq: int
    valid_until: datetime
    queued: bool


class EnergyToday(_Schema):
    """Panel energy since local midnight, from the 20-minute rows up to the last cycle."""

    since: datetime = Field(description="local midnight in the site's time zone")
    until: datetime | None = Field(description="the last 20-minute row counted")
    cooling_kwh: float = Field(description="thermal energy removed, kWh (>= 0)")
    heating_kwh: float = Field(description="thermal energy supplied, kWh (>= 0)")
    periods: int = Field(description="20-minute rows with a heat_energy reading")


class RoomStatus(_Schema):
    room: str
    mode: str
    reason: str
    degraded: str | None
    supply_mode: str
    model_loaded: bool
    override: OverridePublic | None
    signals: dict[str, SignalPublic]
    plan: dict[str, Any] | None
    last_command: CommandPublic | None
    last_cycle: datetime | None
    next_cycle: datetime | None
    energy_today: EnergyToday
    store_error: str | None
    topics: dict[str, str]


class StatusPublic(_Schema):
    site: str
    timezone: str = Field(description="the site's time zone (comfort band, energy today)")
    now: datetime
    broker_connected: bool
    reload_error: str | None
    rooms: dict[str, RoomStatus]


class OverrideCreate(_Schema):
    """Force the thermostat fallback, until a time or until ended."""

    until: datetime | None = Field(None, description="ISO 8601 with a time zone; omit for "
                                   "an open-ended override")
    reason: str = Field("operator override", min_length=1, max_length=200)


class OverrideState(_Schema):
    room: str
    override: OverridePublic | None
    audit: list[dict[str, Any]]


class HistoryReading(_Schema):
    ts: datetime
    room_temperature: float | None
    neighbor_temperature: float | None
    ambient_temperature: float | None
    solar_irradiance: float | None
    heat_energy: float | None


class HistoryDecision(_Schema):
    ts: datetime
    mode: str
    reason: str
    duty: float
    seq: int | None
    solver: str | None
    status: str | None
    solve_time_ms: float | None
    degraded: str | None
    plan: dict[str, Any] | None


class HistoryPublic(_Schema):
    room: str
    since: datetime
    until: datetime
    readings: list[HistoryReading]
    decisions: list[HistoryDecision]


class ReloadResult(_Schema):
    rooms: dict[str, str]
