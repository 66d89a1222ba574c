"""One MQTT message to a room's inputs: the path of the live runtime and of the backtest.

:func:`ingest` routes a message by its topic (:func:`service.topics.route_topic`) to the room of
its base, refuses it unread above :data:`MAX_PAYLOAD_BYTES`, parses it with the contract's
parsers and hands it to the room's inputs; a valve command on the room's own topic (the retained
one, or the echo of one published) goes to the room's ``observe_command``, which only reads its
seq. The result says what became of the message in the labels of the payload counters
(``icnn_mpc_accepted_payloads_total{kind}``, ``icnn_mpc_rejected_payloads_total{kind,reason}``);
counting and logging it is the caller's.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

from service.inputs import ACCEPTANCE_REASONS, RoomInputs
from service.topics import (
    PAYLOAD_REASONS,
    PayloadError,
    TopicKind,
    TopicRoute,
    ValveCommandPayload,
    parse_forecast,
    parse_sensor,
    parse_supply_mode,
    parse_valve_command,
    route_topic,
)

#: larger MQTT payloads are refused unread (a forecast of 10,000 steps is about 0.6 MB)
MAX_PAYLOAD_BYTES = 1_000_000
#: the reasons of :func:`ingest` itself: too large to read, a valve command noted but not taken
#: (``observe_command``), a fault of ours while handling the message
INGEST_REASONS = ("oversized", "unknown_seq", "internal_error")
#: every reason a :class:`Rejected` carries: the bounded label values of the rejection counter
REJECTION_REASONS: tuple[str, ...] = tuple(dict.fromkeys(
    PAYLOAD_REASONS + ACCEPTANCE_REASONS + INGEST_REASONS))


class InputRoom(Protocol):
    """What :func:`ingest` needs of a room (a :class:`service.controller.RoomController`)."""

    @property
    def inputs(self) -> RoomInputs: ...

    def observe_command(self, command: ValveCommandPayload) -> str | None:
        """Note a valve command seen on the room's topic; None where taken, else the reason."""


@dataclass(frozen=True)
class Accepted:
    """The message was taken: a reading, supply mode or forecast kept by the room's inputs, or a
    valve command's seq noted by the room."""

    kind: TopicKind


@dataclass(frozen=True)
class Rejected:
    """The message was refused: ``reason`` is one of :data:`REJECTION_REASONS`; ``message`` one
    line naming the topic, for the log; ``error`` the exception of an ``internal_error``."""

    kind: TopicKind
    reason: str
    message: str
    error: Exception | None = None


@dataclass(frozen=True)
class NotOurs:
    """The topic is no room's command or input topic: the message is ignored, uncounted."""


NOT_OURS = NotOurs()
Ingested = Accepted | Rejected | NotOurs


def ingest(topic: str, payload: bytes, received_s: float,
           rooms: Mapping[str, InputRoom]) -> Ingested:
    """Route, parse, check and keep one message that arrived at ``received_s`` (UTC s on the
    controller's clock: a bare-number reading is stamped with it, and the readings' ages are
    judged by it); ``rooms`` by base topic.

    Returns :data:`NOT_OURS` where the topic is not a command or input topic of one of
    ``rooms``; else :class:`Accepted` or :class:`Rejected`, never raising: a fault of ours is
    the rejection ``internal_error`` with its exception.
    """
    route = route_topic(topic)
    room = None if route is None else rooms.get(route.base)
    if route is None or room is None:
        return NOT_OURS
    kind = route.kind
    if len(payload) > MAX_PAYLOAD_BYTES:
        return Rejected(kind, "oversized", f"{topic}: {len(payload)} bytes")
    try:
        why = _deliver(room, route, payload, received_s)
    except PayloadError as exc:
        return Rejected(kind, exc.reason, str(exc))
    except Exception as exc:  # a bug of ours, never a reason to lose the message's count
        return Rejected(kind, "internal_error", f"{topic}: {type(exc).__name__}: {exc}", exc)
    if why is None:
        return Accepted(kind)
    if kind == "valve_command":
        return Rejected(kind, why, f"{topic}: not taken as the seq floor ({why})")
    return Rejected(kind, why, f"{topic}: rejected ({why})")


def _deliver(room: InputRoom, route: TopicRoute, payload: bytes, received_s: float) -> str | None:
    """Parse ``payload`` as its route's kind and hand it to ``room``; the reason it was refused,
    or None. Raises PayloadError where it does not follow the contract."""
    if route.kind == "valve_command":
        return room.observe_command(parse_valve_command(payload))
    if route.kind == "sensor":
        reading = parse_sensor(route.name, payload, received_s)
        return room.inputs.accept_sensor(route.name, reading.value, reading.ts.timestamp(),
                                         received_s)
    if route.kind == "supply_mode":
        mode = parse_supply_mode(payload, received_s)
        return room.inputs.accept_supply_mode(mode.value, mode.ts.timestamp(), received_s)
    return room.inputs.accept_forecast(parse_forecast(payload), received_s)
