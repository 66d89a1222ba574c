"""The thermostat-fallback override of a room: see it, set it (optionally until a time), end it.

Setting and ending need the bearer token; both are audited with the caller's address.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, status

from service.api.deps import (
    AUTH_RESPONSES,
    Caller,
    RuntimeDep,
    problems,
    sim_datetime,
    unprocessable,
)
from service.api.schemas import OverrideCreate, OverridePublic, OverrideState
from service.controller import RoomController
from service.runtime import Runtime
from service.store import StoreError

router = APIRouter(prefix="/rooms", tags=["override"])
_UNKNOWN: dict[int | str, dict[str, Any]] = problems({404: {"description": "no such room"}})
_AUTH: dict[int | str, dict[str, Any]] = problems({
    **AUTH_RESPONSES, 503: {"description": "the store refused the change"}})
#: the latest ``until`` an override may have: a date the store and the API can still write
MAX_OVERRIDE_DAYS = 3660


def _room(runtime: Runtime, room: str) -> RoomController:
    controller = runtime.rooms.get(room)
    if controller is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no room {room!r}")
    return controller


def _state(runtime: Runtime, controller: RoomController) -> OverrideState:
    o = controller.override
    try:
        audit = runtime.store.audit(controller.name, limit=20)
    except StoreError:
        audit = []
    return OverrideState(
        room=controller.name,
        override=None if o is None else OverridePublic(
            room=o.room, since=sim_datetime(o.since_s), until=sim_datetime(o.until_s),
            reason=o.reason, actor=o.actor),
        audit=audit,
    )


@router.get("/{room}/override", response_model=OverrideState, responses=_UNKNOWN)
def get_override(room: str, runtime: RuntimeDep) -> OverrideState:
    return _state(runtime, _room(runtime, room))


@router.put("/{room}/override", response_model=OverrideState,
            responses={**_UNKNOWN, **_AUTH,
                       **problems({400: {"description": "the body is not JSON"},
                                   422: {"description": "until is not in the future"}})})
def put_override(room: str, body: OverrideCreate, runtime: RuntimeDep,
                 caller: Caller) -> OverrideState:
    """Force the thermostat fallback now; it publishes ``thermostat`` commands within a minute."""
    controller = _room(runtime, room)
    now = runtime.clock.now_s()
    until_s = None
    if body.until is not None:
        if body.until.tzinfo is None:
            raise unprocessable(("body", "until"),
                                "needs a time zone (e.g. 2026-07-01T18:00:00Z)")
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
def delete_override(room: str, runtime: RuntimeDep, caller: Caller) -> OverrideState:
    """End the override; the MPC decides again from the next cycle."""
    controller = _room(runtime, room)
    try:
        controller.clear_override(caller, runtime.clock.now_s())
    except StoreError as exc:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE,
                            f"the store refused to end the override: {exc}") from None
    return _state(runtime, controller)
