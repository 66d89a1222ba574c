"""The thermostat-fallback override of a room: see it, set it (optionally until a time), end it.

Setting and ending need the bearer token; both are audited with the caller's address. The body
of a PUT is strict JSON (``deps.StrictJsonRoute``) of at most ``security.MAX_BODY_BYTES``.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Path, status

from service.api.deps import (
    AUTH_RESPONSES,
    TOO_LARGE,
    Caller,
    RuntimeDep,
    StrictJsonRoute,
    problems,
    unprocessable,
)
from service.api.schemas import (
    MAX_OVERRIDE_DAYS,
    MAX_ROOM_CHARS,
    OverrideCreate,
    OverrideState,
)
from service.controller import RoomController
from service.runtime import Runtime
from service.status import OverridePublic
from service.store import StoreError

router = APIRouter(prefix="/rooms", tags=["override"], route_class=StrictJsonRoute)
_UNKNOWN: dict[int | str, dict[str, Any]] = problems({404: {"description": "no such room"}})
_AUTH: dict[int | str, dict[str, Any]] = problems({
    **AUTH_RESPONSES, 503: {"description": "the store refused the change"}})
Room = Annotated[str, Path(max_length=MAX_ROOM_CHARS)]


def _room(runtime: Runtime, room: str) -> RoomController:
    controller = runtime.rooms.get(room)
    if controller is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no room {room!r}")
    return controller


def _state(runtime: Runtime, controller: RoomController) -> OverrideState:
    o = controller.override
    try:
        audit = [e for e in runtime.store.audit(controller.name, limit=100)
                 if e.event.startswith("override")][:20]
    except StoreError:
        audit = []
    return OverrideState(room=controller.name,
                         override=None if o is None else OverridePublic.of(o), audit=audit)


@router.get("/{room}/override", response_model=OverrideState, responses=_UNKNOWN)
def get_override(room: Room, runtime: RuntimeDep) -> OverrideState:
    return _state(runtime, _room(runtime, room))


@router.put("/{room}/override", response_model=OverrideState,
            responses={**_UNKNOWN, **_AUTH,
                       **problems({400: {"description": "the body is not JSON"}, **TOO_LARGE,
                                   422: {"description": "a bad body, or until not within the "
                                         f"next {MAX_OVERRIDE_DAYS} days"}})})
def put_override(room: Room, body: OverrideCreate, runtime: RuntimeDep,
                 caller: Caller) -> OverrideState:
    """Force the thermostat fallback now; it publishes ``thermostat`` commands within a minute.
    ``until``, where given, is after the controller's now and at most ``MAX_OVERRIDE_DAYS``
    days ahead."""
    controller = _room(runtime, room)
    now = runtime.clock.now_s()
    until_s = None
    if body.until is not None:
        until_s = body.until.timestamp()
        if until_s <= now:
            raise unprocessable(("body", "until"),
                                "must be in the future (the controller's clock)")
        if until_s > now + MAX_OVERRIDE_DAYS * 86400:
            raise unprocessable(("body", "until"), f"must be within {MAX_OVERRIDE_DAYS} days; "
                                "omit it for an override without end")
    try:
        controller.set_override(body.reason, until_s, caller, now)
    except StoreError as exc:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE,
                            f"the store refused the override: {exc}") from None
    return _state(runtime, controller)


@router.delete("/{room}/override", response_model=OverrideState, responses={**_UNKNOWN, **_AUTH})
def delete_override(room: Room, runtime: RuntimeDep, caller: Caller) -> OverrideState:
    """End the override; the MPC decides again from the next cycle."""
    controller = _room(runtime, room)
    try:
        controller.clear_override(caller, runtime.clock.now_s())
    except StoreError as exc:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE,
                            f"the store refused to end the override: {exc}") from None
    return _state(runtime, controller)
