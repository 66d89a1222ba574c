"""The MQTT contract in code: every topic name and payload schema of icnn-mpc, in one place.

Topics below ``<base>`` (default ``icnn-mpc/<site>/<room>``): ``sensor/<name>`` and
``sensor/supply_mode`` (gateway -> controller), ``forecast/weather`` (weather source ->
controller, retained), ``valve/command`` (controller -> gateway, QoS 1, retained, expiry
:func:`command_expiry_s`) and ``controller/status`` (controller -> anyone, retained); the site's
``icnn-mpc/<site>/controller/availability`` is the connection's last will. Timestamps are
ISO 8601 with a UTC offset or ``Z``, in the time base of :mod:`service.clock`.

The ``parse_*`` functions raise :class:`PayloadError` naming topic and field, with a ``reason``
from :data:`PAYLOAD_REASONS` (the kind of the first problem, never the payload's text);
:func:`route_topic` reads a topic back into its room's base, message kind and sensor name.
``docs/mqtt-contract.md`` is the whole contract for a gateway's writer.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Annotated, Any, Literal, TypeVar, get_args

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PlainSerializer,
    ValidationError,
    model_validator,
)
from pydantic_core import PydanticCustomError

from models.errors import DataError
from models.signals import SENSOR_NAMES
from models.timebase import format_utc

#: plausible ranges of the sensor values (unit in the name's documentation)
SENSOR_RANGES: dict[str, tuple[float, float]] = {
    "room_temperature": (-40.0, 80.0),
    "neighbor_temperature": (-40.0, 80.0),
    "ambient_temperature": (-60.0, 60.0),
    "solar_irradiance": (0.0, 2000.0),
    "heat_energy": (-100.0, 100.0),
}

VALVE_COMMAND_QOS = 1
FORECAST_QOS = 1
STATUS_QOS = 1
#: the controller's last will on the status topic (a bare string, not JSON)
STATUS_OFFLINE_PAYLOAD = b"offline"
CommandMode = Literal["mpc", "thermostat"]
COMMAND_MODES: tuple[str, ...] = get_args(CommandMode)
#: every valve command's ``seq`` is below this: it survives a JSON number in any client (a
#: double holds every integer up to 2**53) and a signed 64-bit column
SEQ_LIMIT = 2**53


#: why a payload was refused: the label values of the rejection counters
PAYLOAD_REASONS = ("empty", "not_utf8", "not_json", "wrong_type", "missing_field",
                   "unknown_field", "not_finite", "out_of_range", "bad_value", "bad_timestamp",
                   "wrong_length", "length_mismatch", "not_increasing", "unknown_sensor",
                   "invalid")

# pydantic's error types -> reasons; the validators below raise the others by name
_ERROR_REASONS = {
    "missing": "missing_field", "extra_forbidden": "unknown_field",
    "finite_number": "not_finite", "greater_than_equal": "out_of_range",
    "less_than_equal": "out_of_range", "greater_than": "out_of_range",
    "less_than": "out_of_range", "literal_error": "bad_value", "too_short": "wrong_length",
    "too_long": "wrong_length", "model_type": "wrong_type", "model_attributes_type": "wrong_type",
    "dict_type": "wrong_type", "list_type": "wrong_type", "float_type": "wrong_type",
    "float_parsing": "wrong_type", "int_type": "wrong_type", "int_parsing": "wrong_type",
    "int_from_float": "wrong_type", "string_type": "wrong_type", "bool_type": "wrong_type",
    "datetime_type": "wrong_type",
}


class PayloadError(DataError):
    """A message that does not follow the contract; the message names topic and field, and
    ``reason`` (one of :data:`PAYLOAD_REASONS`) says what kind of problem it is."""

    def __init__(self, message: str, reason: str = "invalid") -> None:
        super().__init__(message)
        self.reason = reason if reason in PAYLOAD_REASONS else "invalid"


def ts_seconds(stamp: datetime) -> float:
    """UTC epoch seconds of an aware datetime."""
    return stamp.timestamp()


def _iso_text(value: Any) -> Any:
    """Only ISO 8601 text (or a datetime, from this process): no epoch numbers, whose unit
    (seconds or milliseconds) pydantic would guess."""
    if isinstance(value, datetime):
        return value
    if not isinstance(value, str):
        raise PydanticCustomError("bad_timestamp",
                                  "expected an ISO 8601 timestamp string, got {got}",
                                  {"got": _short(value)})
    try:
        return datetime.fromisoformat(value)
    except ValueError:
        raise PydanticCustomError("bad_timestamp", "not an ISO 8601 timestamp: {got}",
                                  {"got": _short(value)}) from None


def _aware_utc(value: datetime) -> datetime:
    if value.tzinfo is None or value.utcoffset() is None:
        raise PydanticCustomError("bad_timestamp", "timestamp needs a time zone (use Z for UTC)")
    try:
        return value.astimezone(UTC)
    except OverflowError:  # 0001-01-01 east of UTC, 9999-12-31 west of it
        raise PydanticCustomError("bad_timestamp", "timestamp out of range") from None


def _number(value: Any) -> Any:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise PydanticCustomError("wrong_type", "expected a number, got {got}",
                                  {"got": _short(value)})
    return value


def _short(value: Any, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters: error texts stay one short line."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _serialize_ts(value: datetime) -> str:
    return format_utc(value.timestamp())


Timestamp = Annotated[
    datetime, BeforeValidator(_iso_text), AfterValidator(_aware_utc), PlainSerializer(_serialize_ts)
]
Number = Annotated[float, BeforeValidator(_number), Field(allow_inf_nan=False)]


class _Payload(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class SensorReading(_Payload):
    """``{"value": 23.4, "ts": "2026-07-01T12:00:00Z"}``"""

    value: Number
    ts: Timestamp


class WeatherForecastPayload(_Payload):
    """``{"ts": [...], "ambient_temperature": [...], "solar_irradiance": [...]}``, retained.

    ``ts`` strictly increasing interval ends; temperature in C, irradiance in W/m2 (>= 0).
    """

    ts: list[Timestamp] = Field(min_length=1, max_length=10000)
    ambient_temperature: list[Annotated[Number, Field(ge=-60.0, le=60.0)]]
    solar_irradiance: list[Annotated[Number, Field(ge=0.0, le=2000.0)]]

    @model_validator(mode="after")
    def _consistent(self) -> WeatherForecastPayload:
        n = len(self.ts)
        for key in ("ambient_temperature", "solar_irradiance"):
            if len(getattr(self, key)) != n:
                raise PydanticCustomError("length_mismatch", "{key} has {got} values, ts has {n}",
                                          {"key": key, "got": len(getattr(self, key)), "n": n})
        if any(b <= a for a, b in zip(self.ts, self.ts[1:], strict=False)):
            raise PydanticCustomError("not_increasing", "ts must be strictly increasing")
        return self

    def times_s(self) -> list[float]:
        return [ts_seconds(t) for t in self.ts]


SupplyMode = Literal["cooling", "heating", "off"]


class SupplyModeReading(_Payload):
    """``{"value": "cooling", "ts": "2026-07-01T12:00:00Z"}``: the supply the panels get."""

    value: SupplyMode
    ts: Timestamp


class ValveCommandPayload(_Payload):
    """``{"duty": 0.42, "period_s": 1200, "mode": "mpc", "seq": 17, "ts": .., "valid_until": ..}``

    The gateway opens the valve for ``duty * period_s`` seconds at the start of each period
    (periods aligned to multiples of ``period_s`` in UTC) until ``valid_until``.
    """

    duty: Annotated[Number, Field(ge=0.0, le=1.0)]
    period_s: Annotated[int, Field(ge=60, le=86400, strict=True)]
    mode: CommandMode
    seq: Annotated[int, Field(ge=0, lt=SEQ_LIMIT, strict=True)]
    ts: Timestamp
    valid_until: Timestamp

    @model_validator(mode="after")
    def _valid_after_ts(self) -> ValveCommandPayload:
        if self.valid_until <= self.ts:
            raise PydanticCustomError("bad_timestamp", "valid_until must be after ts")
        return self


class ControllerStatusPayload(BaseModel):
    """Retained controller state; other keys (a last-cycle summary, ...) are allowed.

    The last will is the bare string ``offline``; :func:`parse_controller_status` maps it to
    ``state="offline"``.
    """

    model_config = ConfigDict(frozen=True, extra="allow")

    state: str = Field(min_length=1, max_length=64)
    mode: str | None = None
    reason: str | None = None
    ts: Timestamp | None = None
    last_cycle: dict[str, Any] | None = None


#: The last levels of a room's valve command topic, after its base.
VALVE_COMMAND_SUFFIX = "/valve/command"
#: The last levels of a room's weather forecast topic, after its base.
FORECAST_WEATHER_SUFFIX = "/forecast/weather"
#: The level between a room's base and a sensor's name (``<base>/sensor/<name>``).
SENSOR_LEVEL = "/sensor/"
#: The name of the supply mode's topic below ``sensor/``: not a sensor of :data:`SENSOR_NAMES`.
SUPPLY_MODE_NAME = "supply_mode"
#: What a message on one of a room's topics carries: the ``kind`` label of the payload counters.
TopicKind = Literal["sensor", "supply_mode", "forecast", "valve_command"]
TOPIC_KINDS: tuple[str, ...] = get_args(TopicKind)


@dataclass(frozen=True)
class Topics:
    """Topic names below one base, e.g. ``Topics.for_room("nest", "umar-bedroom-1")``."""

    base: str

    def __post_init__(self) -> None:
        base = self.base
        if not base or base.startswith("/") or base.endswith("/") or "//" in base:
            raise DataError(f"MQTT base topic {base!r}: must be non-empty, without leading, "
                            "trailing or double slashes")
        if any(c in base for c in "+#\x00"):
            raise DataError(f"MQTT base topic {base!r}: must not contain '+', '#' or NUL")

    @classmethod
    def for_room(cls, site: str, room: str) -> Topics:
        """The default base ``icnn-mpc/<site>/<room>``."""
        return cls(f"icnn-mpc/{site}/{room}")

    def sensor(self, name: str) -> str:
        if name not in SENSOR_NAMES:
            raise DataError(f"unknown sensor {name!r}; expected one of {', '.join(SENSOR_NAMES)}")
        return f"{self.base}{SENSOR_LEVEL}{name}"

    @property
    def sensor_wildcard(self) -> str:
        return f"{self.base}{SENSOR_LEVEL}+"

    @property
    def supply_mode(self) -> str:
        return f"{self.base}{SENSOR_LEVEL}{SUPPLY_MODE_NAME}"

    @property
    def forecast_weather(self) -> str:
        return self.base + FORECAST_WEATHER_SUFFIX

    @property
    def valve_command(self) -> str:
        return self.base + VALVE_COMMAND_SUFFIX

    @property
    def controller_status(self) -> str:
        return f"{self.base}/controller/status"

    def sensor_name(self, topic: str) -> str | None:
        """The sensor name of a ``<base>/sensor/<name>`` topic, or None."""
        prefix = self.base + SENSOR_LEVEL
        if topic.startswith(prefix) and topic[len(prefix):] in SENSOR_NAMES:
            return topic[len(prefix):]
        return None


@dataclass(frozen=True)
class TopicRoute:
    """Where a message on a room's topic goes: the room's ``base`` topic, the ``kind`` of
    message, and for ``sensor`` and ``supply_mode`` the ``name`` below ``sensor/`` (for
    ``sensor`` possibly a name the contract does not know: :func:`parse_sensor` refuses it as
    ``unknown_sensor``); ``""`` for the other kinds."""

    base: str
    kind: TopicKind
    name: str = ""


def route_topic(topic: str) -> TopicRoute | None:
    """Where a room's command or input ``topic`` goes (base, kind, sensor name); else None.

    Tried in order: ``<base>/valve/command``, ``<base>/sensor/<name>`` (``<name>``: all after the
    last ``/sensor/``; ``supply_mode`` is the supply mode's), ``<base>/forecast/weather``. Any base
    is returned: whether it is a room's is the caller's question. The inverse of :class:`Topics`:
    ``route_topic(Topics(b).sensor(n))`` is ``TopicRoute(b, "sensor", n)``.
    """
    if topic.endswith(VALVE_COMMAND_SUFFIX):
        return TopicRoute(topic[: -len(VALVE_COMMAND_SUFFIX)], "valve_command")
    if SENSOR_LEVEL in topic:
        base, name = topic.rsplit(SENSOR_LEVEL, 1)
        return TopicRoute(base, "supply_mode" if name == SUPPLY_MODE_NAME else "sensor", name)
    if topic.endswith(FORECAST_WEATHER_SUFFIX):
        return TopicRoute(topic[: -len(FORECAST_WEATHER_SUFFIX)], "forecast")
    return None


def command_expiry_s(period_s: float, speed: float = 1.0) -> int:
    """MQTT 5 message expiry interval of a valve command renewed every ``period_s`` (the MPC's
    every 20-minute cycle, the thermostat's every minute): two renewals, in wall-clock
    seconds."""
    return max(1, math.ceil(2.0 * period_s / speed))


# --------------------------------------------------------------------------------------------
# parsing and encoding


def _load(topic: str, payload: bytes | bytearray | str) -> Any:
    if not payload or not payload.strip():
        raise PayloadError(f"{topic}: not JSON: empty payload", "empty")
    try:
        text = payload.decode("utf-8") if isinstance(payload, bytes | bytearray) else payload
    except UnicodeDecodeError as exc:
        raise PayloadError(f"{topic}: not JSON: not UTF-8 ({exc.reason} at byte {exc.start})",
                           "not_utf8") from None
    try:
        return json.loads(text)
    # ValueError: besides JSONDecodeError, an integer of more than 4300 digits;
    # RecursionError: arrays or objects nested too deep
    except (ValueError, RecursionError) as exc:
        raise PayloadError(f"{topic}: not JSON: {str(exc)[:120]}", "not_json") from None


_Model = TypeVar("_Model", bound=BaseModel)


def _validate(model: type[_Model], topic: str, data: Any) -> _Model:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors()
        problems = []
        for err in errors[:5]:
            where = ".".join(str(p) for p in err["loc"]) or "payload"
            got = "" if err["type"] == "missing" else f" (got {_short(err.get('input'))})"
            problems.append(f"{where}: {err['msg']}{got}")
        if len(errors) > 5:
            problems.append(f"and {len(errors) - 5} more")
        first = errors[0]["type"]
        raise PayloadError(f"{topic}: " + "; ".join(problems),
                           _ERROR_REASONS.get(first, first)) from None


def parse_sensor(name: str, payload: bytes | bytearray | str, received_s: float) -> SensorReading:
    """A sensor message; a bare number gets ``ts`` = ``received_s`` (simulated UTC seconds)."""
    topic = f"sensor/{name}"
    if name not in SENSOR_RANGES:
        raise PayloadError(f"{topic}: unknown sensor", "unknown_sensor")
    data = _load(topic, payload)
    if isinstance(data, int | float) and not isinstance(data, bool):
        data = {"value": data, "ts": format_utc(received_s)}
    reading = _validate(SensorReading, topic, data)
    lo, hi = SENSOR_RANGES[name]
    if not lo <= reading.value <= hi:
        raise PayloadError(f"{topic}: value: {reading.value} outside [{lo}, {hi}]", "out_of_range")
    return reading


def parse_supply_mode(payload: bytes | bytearray | str, received_s: float) -> SupplyModeReading:
    """The supply mode; a bare JSON string (``"cooling"``) gets ``ts`` = ``received_s``."""
    topic = "sensor/supply_mode"
    data = _load(topic, payload)
    if isinstance(data, str):
        data = {"value": data, "ts": format_utc(received_s)}
    return _validate(SupplyModeReading, topic, data)


def supply_mode_payload(value: str, time_s: float) -> bytes:
    return encode(_validate(SupplyModeReading, "sensor/supply_mode",
                            {"value": value, "ts": _dt(time_s)}))


def parse_forecast(payload: bytes | bytearray | str) -> WeatherForecastPayload:
    return _validate(WeatherForecastPayload, "forecast/weather", _load("forecast/weather", payload))


def parse_valve_command(payload: bytes | bytearray | str) -> ValveCommandPayload:
    return _validate(ValveCommandPayload, "valve/command", _load("valve/command", payload))


#: what a gateway does with a well-formed valve command (:func:`judge_valve_command`)
CommandVerdict = Literal["accepted", "expired", "future", "stale"]


def judge_valve_command(command: ValveCommandPayload, now_s: float,
                        held: tuple[float, int] | None, expiry_s: float | None,
                        future_tolerance_s: float) -> tuple[CommandVerdict, float, float]:
    """The contract's rule for a valve command arriving at ``now_s`` (UTC s, the gateway's
    clock): expired if its validity (``valid_until``, cut to ``now_s + expiry_s`` when the
    broker forwarded an MQTT expiry, in seconds of the gateway's clock) is over; refused if its
    ``ts`` is more than ``future_tolerance_s`` ahead; stale unless (ts, seq) is newer than the
    ``held`` command's; else accepted. Returns (verdict, ts_s, valid_until_s)."""
    ts_s, valid_until_s = ts_seconds(command.ts), ts_seconds(command.valid_until)
    if expiry_s is not None:
        valid_until_s = min(valid_until_s, now_s + float(expiry_s))
    if valid_until_s <= now_s:
        return "expired", ts_s, valid_until_s
    if ts_s > now_s + future_tolerance_s:
        return "future", ts_s, valid_until_s
    if held is not None and (ts_s, command.seq) <= held:
        return "stale", ts_s, valid_until_s
    return "accepted", ts_s, valid_until_s


def parse_controller_status(payload: bytes | bytearray | str) -> ControllerStatusPayload:
    raw = payload.decode("utf-8", "replace") if isinstance(payload, bytes | bytearray) else payload
    if raw.strip() == STATUS_OFFLINE_PAYLOAD.decode():
        return ControllerStatusPayload(state="offline")
    return _validate(ControllerStatusPayload, "controller/status",
                     _load("controller/status", raw))


def encode(payload: BaseModel) -> bytes:
    """The JSON bytes of a payload model."""
    return payload.model_dump_json().encode("utf-8")


def sensor_payload(value: float, time_s: float) -> bytes:
    return encode(SensorReading(value=value, ts=_dt(time_s)))


def forecast_payload(
    times_s: list[float], ambient_temperature_c: list[float], solar_irradiance_w_m2: list[float]
) -> bytes:
    return encode(WeatherForecastPayload(
        ts=[_dt(t) for t in times_s],
        ambient_temperature=ambient_temperature_c,
        solar_irradiance=solar_irradiance_w_m2,
    ))


def valve_command_payload(
    duty: float, period_s: int, mode: str, seq: int, time_s: float, valid_until_s: float
) -> bytes:
    command = _validate(ValveCommandPayload, "valve/command", {
        "duty": duty, "period_s": period_s, "mode": mode, "seq": seq, "ts": _dt(time_s),
        "valid_until": _dt(valid_until_s),
    })
    return encode(command)


def _dt(time_s: float) -> datetime:
    return datetime.fromtimestamp(math.floor(time_s), tz=UTC)
