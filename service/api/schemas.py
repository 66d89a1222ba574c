"""Request and response schemas of the REST API (one family per entity); a room's status
(:class:`service.status.RoomStatus`) is the controller's own.

Every time the API takes (:data:`ApiTime`, in a body or a query) is an ISO 8601 string with a
UTC offset or ``Z``, between :data:`MIN_TIME` and :data:`MAX_TIME`: a building's data lies in
that range, and so every sum and difference of the routes stays within what ``datetime`` and the
store can hold. Every string a request carries has a bounded length.
"""

from __future__ import annotations

import re
from datetime import UTC, datetime
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field

from models.control.decision import Plan
from service.status import LifecyclePublic, OverridePublic, RoomStatus
from service.store import AuditEvent

MIN_TIME = datetime(1970, 1, 1, tzinfo=UTC)
MAX_TIME = datetime(3000, 1, 1, tzinfo=UTC)
#: the longest override reason, in characters
MAX_REASON_CHARS = 200
#: the latest end of an override, days after the controller's now (longer: omit ``until``)
MAX_OVERRIDE_DAYS = 366
#: the longest room name a path or a query may carry (the configuration's names are shorter)
MAX_ROOM_CHARS = 64
_ISO_TIME = re.compile(
    r"\d{4}-\d{2}-\d{2}[Tt ]\d{2}:\d{2}(:\d{2}(\.\d{1,9})?)?([Zz]|[+-]\d{2}:\d{2})")


def _iso_string(value: Any) -> Any:
    """Only a string in the ISO 8601 form with an offset: no epoch number, no naive time."""
    if isinstance(value, datetime):  # built in Python, not parsed from a request
        return value
    if not isinstance(value, str) or _ISO_TIME.fullmatch(value) is None:
        raise ValueError("needs an ISO 8601 time with a UTC offset or Z "
                         "(e.g. 2026-07-01T18:00:00Z)")
    return value


def _in_range(value: datetime) -> datetime:
    if value.tzinfo is None:
        raise ValueError("needs a UTC offset or Z (e.g. 2026-07-01T18:00:00Z)")
    # an aware comparison: no conversion, so 9999-12-31T23:59:59-14:00 cannot overflow
    if not MIN_TIME <= value < MAX_TIME:
        raise ValueError(f"must lie between {MIN_TIME:%Y-%m-%d} and {MAX_TIME:%Y-%m-%d} (UTC)")
    return value


ApiTime = Annotated[datetime, BeforeValidator(_iso_string), AfterValidator(_in_range)]


class _Schema(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Problem(_Schema):
    """The body of a refusal (401, 403, 404, 413, 429, 503, and 400 for a body that cannot be
    read as JSON text)."""

    detail: str


class ValidationIssue(_Schema):
    loc: list[str | int] = Field(description="where: body, query or path, then the field")
    msg: str
    type: str


class ValidationProblem(_Schema):
    """The body of a 422: where and what is wrong, at most 10 issues; never the input."""

    detail: list[ValidationIssue]


class Health(_Schema):
    status: str
    uptime_s: float


class StatusPublic(_Schema):
    site: str
    timezone: str = Field(description="the site's time zone (comfort band, energy today)")
    now: datetime
    broker_connected: bool
    reload_error: str | None
    rooms: dict[str, RoomStatus]


class OverrideCreate(_Schema):
    """Force the thermostat fallback, until a time or until ended."""

    until: ApiTime | None = Field(
        None, description="ISO 8601 with a UTC offset or Z, after the controller's now and at "
        f"most {MAX_OVERRIDE_DAYS} days ahead; omit for an open-ended override")
    reason: str = Field("operator override", min_length=1, max_length=MAX_REASON_CHARS,
                        pattern=r"^[^\x00-\x1f\x7f]+$", description="one line of text")


class OverrideState(_Schema):
    room: str
    override: OverridePublic | None
    audit: list[AuditEvent]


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
    kind: str = Field(description="what decided (models.control.decision.DecisionKind)")
    reason: str
    duty: float
    seq: int | None
    solver: str | None
    status: str | None
    solve_time_ms: float | None
    degraded: str | None
    plan: Plan | None


class HistoryPublic(_Schema):
    room: str
    since: datetime
    until: datetime
    readings: list[HistoryReading]
    decisions: list[HistoryDecision]


class ModelVersion(_Schema):
    """One stored model version of a commissioned room (``service.registry``)."""

    version: str
    form: str
    created: datetime
    accepted: bool = Field(description="the gate accepted it (models.icnn.gate)")
    reason: str
    role: str = Field(description="live, candidate, or empty")
    gate: list[dict[str, Any]] = Field(description="the gate's figures per artifact")
    data: dict[str, Any] | None


class ModelVersions(_Schema):
    room: str
    lifecycle: LifecyclePublic | None
    versions: list[ModelVersion]
    audit: list[AuditEvent]


class PromoteRequest(_Schema):
    force: bool = Field(False, description="promote a version the gate rejected")


class ReloadResult(_Schema):
    rooms: dict[str, str]
