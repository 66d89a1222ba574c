"""A commissioned room's model versions: see them, promote one, roll back.

Promoting and rolling back need the bearer token and are audited with the caller's address; a
version the gate rejected is promoted only with ``force``. The body of a POST is strict JSON
(``deps.StrictJsonRoute``), and may be left out.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Path, status

from models.errors import ConfigError
from service.api.deps import (
    AUTH_RESPONSES,
    TOO_LARGE,
    Caller,
    RuntimeDep,
    StrictJsonRoute,
    problems,
)
from service.api.schemas import MAX_ROOM_CHARS, ModelVersion, ModelVersions, PromoteRequest
from service.controller import RoomController
from service.registry import VERSION_PATTERN, summary
from service.runtime import Runtime
from service.status import sim_datetime
from service.store import StoreError

router = APIRouter(prefix="/rooms", tags=["models"], route_class=StrictJsonRoute)
_UNKNOWN: dict[int | str, dict[str, Any]] = problems({
    404: {"description": "no such room, or it does not commission itself"}})
_CHANGE: dict[int | str, dict[str, Any]] = problems({
    **AUTH_RESPONSES, **TOO_LARGE, 400: {"description": "the body is not JSON"},
    409: {"description": "the version cannot be made live (rejected by the gate without "
          "force, unreadable, or no previous version)"}})
Room = Annotated[str, Path(max_length=MAX_ROOM_CHARS)]
Version = Annotated[str, Path(max_length=64, pattern=VERSION_PATTERN.pattern)]


def _room(runtime: Runtime, room: str) -> RoomController:
    controller = runtime.rooms.get(room)
    if controller is None or controller.commissioning is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            f"no room {room!r} that commissions itself")
    return controller


def _versions(runtime: Runtime, controller: RoomController) -> ModelVersions:
    commissioning = controller.commissioning
    assert commissioning is not None
    state = commissioning.state
    rows = summary(commissioning.registry.versions(controller.name), state.live,
                   state.candidate)
    try:
        audit = [e for e in runtime.store.audit(controller.name, limit=50)
                 if e.event.startswith("lifecycle")]
    except StoreError:
        audit = []
    return ModelVersions(
        room=controller.name,
        lifecycle=controller.status(runtime.clock.now_s(), None).lifecycle,
        versions=[ModelVersion(version=r["version"], form=r["form"],
                               created=sim_datetime(r["created_s"]), accepted=r["accepted"],
                               reason=r["reason"], role=r["role"], gate=r["gate"],
                               data=r["data"]) for r in rows],
        audit=audit[:20])


@router.get("/{room}/models", response_model=ModelVersions, responses=_UNKNOWN)
def get_models(room: Room, runtime: RuntimeDep) -> ModelVersions:
    """Every stored version with the gate's verdict and figures, and the room's lifecycle."""
    return _versions(runtime, _room(runtime, room))


@router.post("/{room}/models/{version}/promote", response_model=ModelVersions,
             responses={**_UNKNOWN, **_CHANGE})
def promote(room: Room, version: Version, runtime: RuntimeDep, caller: Caller,
            body: PromoteRequest | None = None) -> ModelVersions:
    """Make ``version`` the live model now; the MPC plans with it from the next cycle."""
    controller = _room(runtime, room)
    try:
        controller.promote(version, f"api:{caller}", runtime.clock.now_s(),
                           force=body is not None and body.force)
    except ConfigError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
    return _versions(runtime, controller)


@router.post("/{room}/models/rollback", response_model=ModelVersions,
             responses={**_UNKNOWN, **_CHANGE})
def rollback(room: Room, runtime: RuntimeDep, caller: Caller) -> ModelVersions:
    """Make the previous live version live again."""
    controller = _room(runtime, room)
    try:
        controller.rollback(f"api:{caller}", runtime.clock.now_s())
    except ConfigError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
    return _versions(runtime, controller)
