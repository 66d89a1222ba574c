"""The live runtime of icnn-mpc: everything that touches the world (broker, clock, disk, HTTP).

One room's cycle is a :class:`RoomController`; a site's rooms, the broker link and the scheduler
are a :class:`Runtime`, served by :func:`create_app`. Settings come from :func:`load_settings`;
the MQTT contract is :class:`Topics` and the parsers of ``service.topics``; every message goes
through ``service.ingest.ingest``; decisions and readings persist in a :class:`Store`. Each
name is imported on first use: importing one module of the package does not import the others
(FastAPI, paho-mqtt, the backtest's simulator).
"""

# ruff: noqa: F401  (the TYPE_CHECKING imports give the lazy names their types)
from __future__ import annotations

from typing import TYPE_CHECKING

from models.exports import lazy_exports

if TYPE_CHECKING:
    from service.api.app import create_app
    from service.backtest.loop import BacktestRun, BacktestSpec, run_backtest
    from service.clock import SimClock
    from service.config import RoomSettings, Settings, load_settings
    from service.controller import PublishedCommand, Publisher, RoomController
    from service.ingest import Accepted, NotOurs, Rejected
    from service.runtime import Runtime, load_room_model
    from service.status import Ready, RoomStatus
    from service.store import AuditEvent, DecisionRecord, GridRow, Override, Store, StoreError
    from service.topics import PayloadError, TopicRoute, Topics, route_topic

#: every public name and the module that defines it, imported on first use
_EXPORTS: dict[str, str] = {
    "RoomSettings": "service.config",
    "Settings": "service.config",
    "load_settings": "service.config",
    "Runtime": "service.runtime",
    "load_room_model": "service.runtime",
    "PublishedCommand": "service.controller",
    "Publisher": "service.controller",
    "RoomController": "service.controller",
    "Ready": "service.status",
    "RoomStatus": "service.status",
    "AuditEvent": "service.store",
    "DecisionRecord": "service.store",
    "GridRow": "service.store",
    "Override": "service.store",
    "Store": "service.store",
    "StoreError": "service.store",
    "PayloadError": "service.topics",
    "TopicRoute": "service.topics",
    "Topics": "service.topics",
    "route_topic": "service.topics",
    "Accepted": "service.ingest",
    "NotOurs": "service.ingest",
    "Rejected": "service.ingest",
    "SimClock": "service.clock",
    "create_app": "service.api.app",
    "BacktestRun": "service.backtest.loop",
    "BacktestSpec": "service.backtest.loop",
    "run_backtest": "service.backtest.loop",
}
__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
