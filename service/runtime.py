"""The running controller of one site: settings, store, models, rooms, MQTT and the scheduler.

:meth:`Runtime.create` builds everything and checks it (settings, model artifacts, the store)
before anything starts, so a wrong setting or a corrupt artifact ends start-up with one line.
The API's lifespan calls :meth:`start` and :meth:`stop`; nothing of it lives in module globals.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

from models.control.decision import RoomModel
from models.control.horizon import parse_steps
from models.errors import ConfigError
from service.clock import SimClock
from service.commissioning import RoomCommissioning
from service.config import RoomSettings, Settings
from service.controller import RoomController
from service.ingest import Accepted, Rejected, ingest
from service.metrics import Metrics
from service.modelfiles import load_models
from service.mqtt import MqttLink
from service.registry import Registry
from service.scheduler import ControlScheduler
from service.status import Ready
from service.store import GridRow, Store, StoreError
from service.topics import Topics
from service.trainer import TrainingJobs

log = logging.getLogger(__name__)

SECONDS_PER_DAY = 86400

#: Wall seconds ``start`` waits at most for the rooms' retained valve commands, and at most
#: after the broker acknowledged the subscriptions (``Runtime._await_retained_commands``;
#: docs/decisions.md says why the wait is this long).
RETAINED_COMMAND_GRACE_S = 2.0
RETAINED_COMMAND_SETTLE_S = 0.5
#: the least solve time limit a room's share of the site cycle budget gives, wall s (a search
#: cut there still returns its best plan and its proven gap, status time_limit)
MIN_SOLVE_SHARE_S = 0.1
#: a cycle waits at most this long for the readings due at its instant, simulated s (a fifth
#: of the period, less than a 5-minute gateway's interval), and at most READING_GRACE_WALL_S
#: wall s (``Runtime.await_due_readings``)
READING_GRACE_S = 240.0
READING_GRACE_WALL_S = 1.0


def load_room_model(room: RoomSettings) -> RoomModel | None:
    """The room's horizon from its artifacts, checked; None for a room without models.

    Raises ConfigError naming the room and the file.
    """
    if not room.models:
        return None
    steps = None if room.steps is None else parse_steps(room.steps)
    return load_models(room.name, room.models, steps, room.solver)


class RateLimitedLog:
    """At most ``per_minute`` log lines per key and minute; the rest are counted and summarised."""

    def __init__(self, logger: logging.Logger, per_minute: int = 5) -> None:
        self._log = logger
        self._per_minute = per_minute
        self._window: dict[str, tuple[float, int]] = {}

    def warning(self, key: str, message: str) -> None:
        now = time.monotonic()
        start, count = self._window.get(key, (now, 0))
        if now - start >= 60.0:
            if count > self._per_minute:
                self._log.warning("%s: %d more like this in the last minute", key,
                                  count - self._per_minute)
            start, count = now, 0
        count += 1
        self._window[key] = (start, count)
        if count <= self._per_minute:
            self._log.warning("%s", message)


@dataclass
class Runtime:
    settings: Settings
    clock: SimClock
    store: Store
    rooms: dict[str, RoomController]
    metrics: Metrics
    link: MqttLink | None = None
    scheduler: ControlScheduler | None = None
    training: TrainingJobs | None = None
    started_wall_s: float = field(default_factory=time.time)
    reload_error: str | None = None
    _by_base: dict[str, RoomController] = field(default_factory=dict)
    _rejections: RateLimitedLog = field(default_factory=lambda: RateLimitedLog(log))

    # -- building --------------------------------------------------------------------------
    @classmethod
    def create(cls, settings: Settings, clock: SimClock, *, connect: bool = True) -> Runtime:
        """Everything checked and built, nothing started. Raises ConfigError (one line)."""
        models = {room.name: load_room_model(room) for room in settings.rooms}
        token = settings.token()
        if token is None:
            log.warning("no API token configured (ICNN_MPC_API_TOKEN[_FILE]): every change of "
                        "state through the API is refused")
        try:
            store = Store(settings.store.path, max_page_count=settings.store.max_page_count,
                          busy_timeout_s=settings.store.busy_timeout_s)
        except StoreError as exc:
            raise ConfigError(f"store: {exc}") from None
        metrics = Metrics()
        metrics.store_pending.set_function(lambda: store.pending_cycles)
        metrics.store_rejected.set_function(lambda: store.rejected_cycles)
        runtime = cls(settings, clock, store, {}, metrics)
        registry = Registry(settings.registry_path)
        if any(room.commissioned for room in settings.rooms):
            runtime.training = TrainingJobs(settings.training, settings.store.path,
                                            settings.registry_path)
        for room in settings.rooms:
            controller = RoomController(
                room, settings.site, settings.timezone, models[room.name], store,
                runtime, metrics, speed=clock.speed,
                availability_topic=settings.availability_topic,
                commissioning=RoomCommissioning(room, store, registry)
                if room.commissioned else None)
            runtime.rooms[room.name] = controller
            runtime._by_base[controller.topics.base] = controller
        if connect:
            runtime.link = MqttLink(settings.mqtt, settings.broker_password(),
                                    settings.availability_topic,
                                    [c.topics for c in runtime.rooms.values()],
                                    runtime.on_message, runtime._on_connection)
        runtime.scheduler = ControlScheduler(clock, settings.period_s, runtime.run_cycle,
                                             runtime.run_minute, runtime.maintenance)
        return runtime

    def start(self) -> None:
        now = self.clock.now_s()
        for room in self.rooms.values():
            room.restore(now)
        if self.link is not None:
            self.link.start()
            self._await_retained_commands(RETAINED_COMMAND_GRACE_S)
        if self.scheduler is not None:
            self.scheduler.start()
        log.info("controller running: %d rooms, %s", len(self.rooms), self.clock.describe())

    def _await_retained_commands(self, grace_s: float) -> None:
        """Wait for the broker's retained command of every room before the first command goes
        out: its seq is where numbering goes on (``observe_command``). The broker sends the
        retained messages right after acknowledging the subscriptions, so the wait ends
        RETAINED_COMMAND_SETTLE_S after the acknowledgement, or as soon as every room has seen
        its command, and never lasts beyond ``grace_s`` (a broker that is away: its retained
        commands floor the numbering when they arrive)."""
        deadline = time.monotonic() + grace_s
        link = self.link
        if link is None or not link.wait_connected(grace_s):
            return
        if not link.wait_subscribed(max(deadline - time.monotonic(), 0.0)):
            return
        settle = min(deadline, time.monotonic() + RETAINED_COMMAND_SETTLE_S)
        for room in self.rooms.values():
            if not room.command_seen.wait(max(settle - time.monotonic(), 0.0)):
                break

    def stop(self) -> None:
        if self.scheduler is not None:
            self.scheduler.shutdown()
        if self.training is not None:
            self.training.stop()
        if self.link is not None:
            self.link.stop([room.topics for room in self.rooms.values()])
        self.store.close()
        log.info("controller stopped")

    # -- Publisher, for the rooms ------------------------------------------------------------
    def publish_command(self, topics: Topics, payload: bytes, expiry_s: int) -> bool:
        if self.link is None:
            return False
        return self.link.publish_command(topics, payload, expiry_s)

    def publish_status(self, topics: Topics, payload: bytes) -> None:
        if self.link is not None:
            self.link.publish_status(topics, payload)

    # -- jobs ---------------------------------------------------------------------------------
    def run_cycle(self, t0_s: int, now_s: float) -> None:
        """Every room's cycle of grid instant ``t0_s``, in turn.

        The rooms' measurement rows are read first, at the wake-up, so a room decided after slow
        solves of others still gets the readings of its instant. Each room's solve time limit is its
        own ``solve_time_limit_s`` or its even share of what is left of ``site_cycle_budget_s``,
        whichever is less (at least :data:`MIN_SOLVE_SHARE_S`).
        """
        self.await_due_readings(t0_s, now_s)
        started = time.perf_counter()
        deadline = started + self.settings.site_cycle_budget_s
        rooms = list(self.rooms.values())
        rows: dict[str, GridRow] = {}
        for room in rooms:
            try:
                rows[room.name] = room.inputs.grid_row(t0_s)
            except Exception:
                log.exception("room %s: reading the row of %d failed", room.name, t0_s)
        for k, room in enumerate(rooms):
            share_s = max((deadline - time.perf_counter()) / (len(rooms) - k), MIN_SOLVE_SHARE_S)
            try:
                room.run_cycle(t0_s, now_s, rows.get(room.name), solve_limit_s=share_s)
            except Exception:
                log.exception("room %s: cycle %d failed", room.name, t0_s)
        self.metrics.site_cycle_seconds.observe(time.perf_counter() - started)
        if self.training is not None:
            try:
                self.training.start_due(self.rooms, now_s)
            except Exception:
                log.exception("starting a training job at %d failed", t0_s)

    def await_due_readings(self, t0_s: int, now_s: float) -> dict[str, list[str]]:
        """Wait until every room's readings stamped at ``t0_s`` that its sensors' cadence makes
        due have come (:meth:`RoomInputs.due`), for at most :data:`READING_GRACE_S` simulated
        s after ``t0_s`` and :data:`READING_GRACE_WALL_S` wall s; returns those still missing
        by room. A gateway's readings of :00 reach the broker just after the wake-up, and at
        an accelerated clock even a millisecond is simulated seconds."""
        budget_s = min(READING_GRACE_WALL_S,
                       (t0_s + READING_GRACE_S - now_s) / max(self.clock.speed, 1e-9))
        deadline = time.monotonic() + budget_s
        waiting = list(self.rooms)
        while True:
            # a room whose due readings came is not due again for this instant
            missing = {name: due for name in waiting
                       if (due := self.rooms[name].inputs.due(t0_s))}
            waiting = list(missing)
            if not missing or time.monotonic() >= deadline:
                if missing:
                    log.debug("cycle %d: not come in time: %s", t0_s, missing)
                return missing
            time.sleep(0.002)

    def run_minute(self, t_s: int, now_s: float) -> None:
        for room in list(self.rooms.values()):
            try:
                room.run_minute(t_s, now_s)
            except Exception:
                log.exception("room %s: minute %d failed", room.name, t_s)
        if self.training is not None:
            try:
                self.training.collect(self.rooms, now_s)
            except Exception:
                log.exception("collecting the training job at %d failed", t_s)

    def maintenance(self, t_s: int, now_s: float) -> None:
        """Nightly: enforce the retention of the store."""
        before = now_s - self.settings.store.retention_days * SECONDS_PER_DAY
        try:
            deleted = self.store.prune(before)
            log.info("maintenance: %d rows older than %d days removed", deleted,
                     self.settings.store.retention_days)
        except StoreError as exc:
            self.metrics.store_errors.labels("prune").inc()
            log.error("maintenance: %s", exc)

    # -- MQTT input ---------------------------------------------------------------------------
    def _on_connection(self, up: bool) -> None:
        self.metrics.connected.set(1 if up else 0)
        if up and self.link is not None and self.link.connections > 1:
            self.metrics.reconnects.inc()

    def on_message(self, topic: str, payload: bytes) -> None:
        """Route, parse, check and keep one message (:func:`service.ingest.ingest`); count and log
        every rejection.

        Every message on a room's sensor, supply-mode or forecast topic is counted exactly once,
        accepted or rejected with a reason (:data:`service.ingest.REJECTION_REASONS`). A message on
        a room's own valve command topic is counted (kind ``valve_command``) only when rejected or
        not taken (``unknown_seq``, :meth:`RoomController.observe_command`). Rejections are logged
        at most a few times a minute per reason; a message on no room's topic is ignored.
        """
        result = ingest(topic, payload, self.clock.now_s(), self._by_base)
        if isinstance(result, Rejected):
            self._reject(result.kind, result.reason, result.message)
            if result.error is not None:
                log.debug("internal error on %s", topic, exc_info=result.error)
        elif isinstance(result, Accepted) and result.kind != "valve_command":
            self.metrics.accepted.labels(result.kind).inc()

    def _reject(self, kind: str, reason: str, message: str) -> None:
        self.metrics.rejected.labels(kind, reason).inc()
        self._rejections.warning(f"rejected {kind} ({reason})",
                                 f"rejected payload: {message}"[:300])

    # -- models ---------------------------------------------------------------------------------
    def reload_models(self, rooms: Sequence[str] | None = None) -> dict[str, str]:
        """Load the configured artifacts again, check them, and swap only those that pass."""
        result: dict[str, str] = {}
        for room in self.settings.rooms:
            if rooms is not None and room.name not in rooms:
                continue
            if self.rooms[room.name].commissioning is not None:
                result[room.name] = "commissioned: its lifecycle names the version that acts"
                continue
            try:
                model = load_room_model(room)
            except ConfigError as exc:
                result[room.name] = f"kept the loaded model: {exc}"
                log.error("reload: %s", exc)
                continue
            self.rooms[room.name].model = model
            result[room.name] = "reloaded" if model is not None else "no model configured"
        errors = [v for v in result.values() if v.startswith("kept")]
        self.reload_error = "; ".join(errors) or None
        log.info("reload: %s", result)
        return result

    # -- what an operator sees ----------------------------------------------------------------
    def ready(self) -> Ready:
        broker = self.link is not None and self.link.connected
        models = all(r.model is not None or not s.models
                     for r, s in zip(self.rooms.values(), self.settings.rooms, strict=True))
        writable = self.store.writable()
        recording = all(room.store_error is None for room in self.rooms.values())
        return Ready(ready=broker and models and writable and recording,
                         broker_connected=broker, models_loaded=models, store_writable=writable,
                         store_recording=recording,
                         store_pending_cycles=self.store.pending_cycles,
                         store_rejected_cycles=self.store.rejected_cycles)

    def next_cycle_s(self) -> float | None:
        return None if self.scheduler is None else self.scheduler.next_cycle_s()
