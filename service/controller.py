"""One room's controller around the decision step: snapshot, checks, decision, command, record.

:meth:`RoomController.run_cycle` (every 20 minutes) turns the interval's readings into a grid
row, decides on the snapshot (:func:`models.control.decision.decide`), publishes the command and
records the cycle in the store. :meth:`RoomController.run_minute` (every minute) steps the
thermostat while it is in charge (fallback or override: mode ``thermostat``, 60 s period) and,
while the MPC is, hands the room to it as soon as a required signal goes stale or the safety
floor applies between cycles (outside the band on the supply's side, or on the other side with
the MPC's pulse open).

Guarantees: every published duty is finite and in [0, 1]; the decision runs on a thread of its
own under a hard time limit, and a solve that raises or overruns leaves the thermostat in charge
(at most :data:`MAX_ABANDONED_SOLVES` hung solves per room are left running); the command goes
out before the cycle is recorded, so a store failure never stops it; without a fresh room
temperature the thermostat keeps its valve state for one period, then closes the valve; ``seq``
increases across restarts (:meth:`service.store.Store.reserve_seq`,
:meth:`RoomController.observe_command`). ``docs/decisions.md`` says why.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, replace
from datetime import datetime
from typing import Any, Literal, Protocol, TypeVar
from zoneinfo import ZoneInfo

import numpy as np

from models.control.decision import (
    Decision,
    DecisionKind,
    DecisionSettings,
    GridHistory,
    Plan,
    RoomModel,
    Snapshot,
    SupplyState,
    band_excursion,
    decide,
    one_step_prediction,
)
from models.control.offset import OneStepPrediction
from models.control.pulse import SwingSample, detrended_swing_k
from models.control.watchdog import WINDOW_S, MpcCycle
from models.errors import ConfigError
from models.room.changeover import Changeover, calendar_mode
from models.room.thermostat import Thermostat
from models.room.valve import duty_from_heat, pwm_open_fraction
from models.signals import SENSOR_NAMES
from models.timebase import BASE_PERIOD_S, format_utc
from service.commissioning import HISTORY_PERIODS as COMMISSIONED_HISTORY_PERIODS
from service.commissioning import RoomCommissioning
from service.config import RoomSettings
from service.inputs import REQUIRED_SENSORS, RoomInputs
from service.lifecycle import PHASES
from service.metrics import Metrics
from service.pulse_watch import PulseWatch
from service.status import (
    CommandPublic,
    EnergyToday,
    LifecyclePublic,
    OverridePublic,
    PulseSwingPublic,
    RoomStatus,
    SignalPublic,
    sim_datetime,
)
from service.store import DecisionRecord, GridRow, Override, Store, StoreError
from service.topics import (
    Topics,
    ValveCommandPayload,
    command_expiry_s,
    valve_command_payload,
)

log = logging.getLogger(__name__)

#: history kept in memory: a day and an hour of grid rows (persistence forecast, warm start)
HISTORY_PERIODS = 25 * 3600 // BASE_PERIOD_S + 1
THERMOSTAT_PERIOD_S = 60
#: how far the excitation's duty may move within a period (its mean moves every minute) for
#: the period to count as one command's swing sample
SAMPLE_DUTY_DRIFT = 0.05
#: the time constant of the thermostat's mean duty that the excitation moves around, s
THERMOSTAT_MEAN_S = 6 * 3600
#: added to the solver's own time limit before the decision counts as hung, s (wall clock)
SOLVE_GRACE_S = 2.0
#: hung decisions of one room left running before the next cycles stop starting new ones
MAX_ABANDONED_SOLVES = 2
#: how far above the committed block end a command on the broker may be numbered and still be
#: taken as this controller's own (one sent while the store refused writes): two years of
#: commands once a minute
SEQ_TRUST_WINDOW = 2**20


class Publisher(Protocol):
    """Where commands and statuses go (the MQTT link, or a recorder in tests and backtests)."""

    def publish_command(self, topics: Topics, payload: bytes, expiry_s: int) -> bool: ...

    def publish_status(self, topics: Topics, payload: bytes) -> None: ...


@dataclass(frozen=True)
class PublishedCommand:
    time_s: int
    duty: float
    mode: str
    period_s: int
    seq: int
    valid_until_s: int
    queued: bool


_T = TypeVar("_T")


def _on_thread(name: str, fn: Callable[[], _T]) -> Future[_T]:
    """Run ``fn`` on a new daemon thread; its result or exception arrives in the future."""
    future: Future[_T] = Future()

    def target() -> None:
        if not future.set_running_or_notify_cancel():
            return
        try:
            future.set_result(fn())
        except BaseException as exc:
            future.set_exception(exc)

    threading.Thread(target=target, name=name, daemon=True).start()
    return future


def _phase_is(commissioning: RoomCommissioning, phase: str) -> Callable[[], float]:
    """1.0 while the room's lifecycle is in ``phase``, else 0.0 (the phase gauge's value)."""
    return lambda: float(commissioning.state.phase == phase)


def _acted_in(plan: Plan | None) -> Literal["cooling", "heating"] | None:
    """The supply mode the duty of the plan's first move acted in; None without a plan, or for
    one recorded before its mode was."""
    mode = None if plan is None else plan.supply_mode
    return "cooling" if mode == "cooling" else "heating" if mode == "heating" else None


class RoomController:
    """One room's controller; thread-safe (cycles, minutes, MQTT and the API call in)."""

    def __init__(
        self,
        settings: RoomSettings,
        site: str,
        timezone: str,
        model: RoomModel | None,
        store: Store,
        publisher: Publisher,
        metrics: Metrics,
        *,
        speed: float = 1.0,
        availability_topic: str = "",
        wall_time: Callable[[], float] = time.perf_counter,
        commissioning: RoomCommissioning | None = None,
    ) -> None:
        self.name = settings.name
        #: the room's lifecycle where it commissions itself (None: ``model`` as placed)
        self.commissioning = commissioning
        if commissioning is not None:
            for phase in PHASES:
                metrics.phase.labels(self.name, phase).set_function(
                    _phase_is(commissioning, phase))
        self.settings = settings
        pulse = settings.commissioning
        #: how much the pulses of hand-placed models swing the room (None: a commissioned room,
        #: which measures its own, or one without models)
        self.pulse_watch = (PulseWatch(store, self.name, settings.pwm_period_s,
                                       pulse.pulse_swing_k, pulse.pulse_min_samples)
                            if commissioning is None and settings.models else None)
        if self.pulse_watch is not None:
            metrics.pulse_swing.labels(self.name).set_function(
                _swing_of(self.pulse_watch))
        self.topics = settings.topics(site)
        self.timezone = ZoneInfo(timezone)
        self._model = model
        self.store = store
        self.publisher = publisher
        self.metrics = metrics
        self.speed = speed
        self.availability_topic = availability_topic
        self._wall = wall_time
        band = settings.comfort_band(timezone)
        #: the room's comfort band (what the dashboard shows and the thermostat keeps)
        self.band = band
        #: the MPC plans against the band narrowed by the planning margin
        self.decision_settings = DecisionSettings(
            settings.planning_band(timezone), settings.mpc_settings(),
            settings.comfort_watchdog(timezone), band if settings.safety_floor else None,
            settings.offset(), round(settings.shortfall_memory_h * 3600))
        self.inputs = RoomInputs({n: settings.max_age_of(n) for n in SENSOR_NAMES},
                                 settings.forecast_max_age_s, future_tolerance_s=60.0 + speed)
        self.thermostat = Thermostat(band, open_margin_k=settings.thermostat.open_margin_k,
                                     hysteresis_k=settings.thermostat.hysteresis_k)
        c = settings.changeover
        self.changeover = Changeover(c.cooling_above_c, c.heating_below_c, c.time_constant_h)
        #: (first, last) (month, day) of the calendar's cooling season (supply_mode)
        self._cooling_season = c.season()
        self._lock = threading.RLock()
        self._history: dict[int, GridRow] = {}
        #: the MPC's cycles of the last day, by grid instant (what the comfort watchdog judges)
        self._mpc_cycles: dict[int, MpcCycle] = {}
        #: the watchdog decided the latest cycle that either it or the MPC decided
        self._watchdog_holding = False
        #: the first-step predictions of the last day's plans whose first move was applied, by
        #: the step's end (what the offset correction measures the model's errors by)
        self._one_step: dict[int, OneStepPrediction] = {}
        #: the duty each cycle applied over the shortfall memory (at least a day), by grid
        #: instant (the panels' shortfall, models.control.shortfall)
        self._applied: dict[int, float] = {}
        self._applied_s = max(WINDOW_S, self.decision_settings.shortfall_memory_s)
        #: what decided the latest cycle (or handed over since); None before the first
        self.kind: DecisionKind | None = None
        self.mode: Literal["mpc", "thermostat"] = "thermostat"
        self.reason = "starting: no cycle yet"
        self.degraded: str | None = None
        self.plan: Plan | None = None
        self.override: Override | None = None
        self.last_command: PublishedCommand | None = None
        self.last_cycle_s: int | None = None
        self.last_solve_ms: float | None = None
        self.store_error: str | None = None
        self._seq_next = 0
        self._seq_end = 0
        self._seq_floor = 0  # above every seq seen on the broker (observe_command)
        self._seq_committed_end = 0  # the end of the last block the store committed
        #: set once a valve command of this room was seen on the broker (see Runtime.start)
        self.command_seen = threading.Event()
        self._abandoned: list[Future[tuple[Decision, Thermostat]]] = []
        self._last_fresh_room_s = -math.inf
        #: after a restart, the MPC command of the process before holds until then (restore)
        self._restored_until_s = -math.inf
        #: the latest valve command of this room seen on the broker and taken (observe_command)
        self._seen_command: ValveCommandPayload | None = None
        #: the excitation is in charge of the valve (commissioning, inside the band)
        self._exciting = False
        #: the thermostat's mean duty of the last hours (the mean of its minute duties since
        #: the start, an exponential one once THERMOSTAT_MEAN_S have passed): what the
        #: excitation moves around, and it waits until the mean spans THERMOSTAT_MEAN_S
        self._thermostat_mean = 0.0
        self._thermostat_minutes = 0
        #: the command of the control period from t0, s: (t0, duty, pulse period), while it
        #: alone drove the valve in every minute so far (a swing sample at the end)
        self._pulse_window: tuple[int, float, int] | None = None

    @property
    def model(self) -> RoomModel | None:
        """The model that acts: the lifecycle's where the room commissions itself
        (:meth:`RoomCommissioning.acting_model`), else the one of the settings."""
        if self.commissioning is not None:
            return self.commissioning.acting_model()
        return self._model

    @model.setter
    def model(self, model: RoomModel | None) -> None:
        self._model = model

    @property
    def history_periods(self) -> int:
        """Grid rows kept: a day and an hour, or more where the model's features reach further
        back (the "mass" form's 36 hours)."""
        need = 0 if self.model is None else self.model.horizon.history_periods + 2
        if self.commissioning is not None:
            need = max(need, COMMISSIONED_HISTORY_PERIODS)
        # the shortfall memory judges the periods it remembers against measured readings
        need = max(need, self.decision_settings.shortfall_memory_s // BASE_PERIOD_S + 2)
        return max(HISTORY_PERIODS, need)

    # -- start-up ------------------------------------------------------------------------------
    def restore(self, now_s: float) -> None:
        """History, override, last decision, sequence numbers and lifecycle from the store."""
        with self._lock:
            if self.commissioning is not None:
                self.commissioning.restore(now_s)
            if self.pulse_watch is not None:
                self.pulse_watch.restore()
            since = int(now_s) - self.history_periods * BASE_PERIOD_S
            last = None
            try:
                for row in self.store.readings(self.name, since, int(now_s)):
                    self._history[row.time_s] = row
                    # the running mean of the supply's change-over starts from the record
                    self.changeover.update(row.ambient_temperature, row.time_s)
                for record in self.store.decisions(self.name, int(now_s) - self._applied_s,
                                                   int(now_s)):
                    self._applied[record.time_s] = record.duty
                    if record.time_s < int(now_s) - WINDOW_S:
                        continue
                    self._remember_watchdog(record.time_s, DecisionKind(record.kind),
                                            record.duty, record.plan)
                    self._remember_prediction(DecisionKind(record.kind), record.plan)
                self.override = self.store.overrides().get(self.name)
                last = self.store.last_decision(self.name)
                self._seq_next, self._seq_end = self.store.reserve_seq(self.name)
                self._seq_committed_end = self._seq_end
            except StoreError as exc:
                self._store_failed("restore", exc)
                # reads work while writes fail: go on after the last block handed out, so the
                # commands of the process before are never numbered again
                try:
                    self._seq_next = self._seq_end = self.store.seq_end(self.name)
                    self._seq_committed_end = self._seq_end
                except StoreError:
                    pass
            if last is not None:
                self.plan = last.plan
                self.last_cycle_s = last.time_s
                self._keep_restored_command(last, now_s)
            if self.override is not None:
                self.kind = DecisionKind.OVERRIDE
                self.mode, self.reason = "thermostat", f"override: {self.override.reason}"
            log.info("room %s: %d h of history, override %s, seq from %d", self.name,
                     len(self._history) * BASE_PERIOD_S // 3600,
                     "on" if self.override else "off", self._seq_next)

    def _keep_restored_command(self, last: DecisionRecord, now_s: float) -> None:
        """The last cycle's MPC command, still valid, stays in force after a restart: no
        thermostat command replaces it until the next cycle decides, or until the required
        readings, were they coming, would have arrived (their maximum age after the restart),
        and only while the broker's retained command is that MPC command
        (:meth:`_restored_command_holds`)."""
        valid_until_s = last.time_s + 2 * BASE_PERIOD_S  # as published by _publish, at the latest
        if last.mode != "mpc" or last.seq is None or valid_until_s <= now_s:
            return
        wait_s = max(self.inputs.max_age(name) for name in REQUIRED_SENSORS)
        self._restored_until_s = min(valid_until_s, now_s + wait_s)
        self.kind, self.mode = DecisionKind.MPC, "mpc"
        self.reason = (f"restarted: the MPC command of {format_utc(last.time_s)} stays in force "
                       "until the next cycle")
        self.last_command = PublishedCommand(last.time_s, last.duty, "mpc",
                                             self._pulse_period_s(), last.seq,
                                             valid_until_s, True)

    def _restored_command_holds(self, now_s: float) -> bool:
        seen = self._seen_command
        return (now_s < self._restored_until_s and seen is not None and seen.mode == "mpc"
                and seen.valid_until.timestamp() > now_s)

    # -- inputs --------------------------------------------------------------------------------
    def supply_mode(self, now_s: float) -> SupplyState:
        """The supply at ``now_s``: the room's fixed setting, else the gateway's, else the
        ambient running-mean rule once it has settled, else the calendar's season."""
        if self.settings.supply_mode != "auto":
            return self.settings.supply_mode
        received = self.inputs.supply_mode()
        if received is not None:
            return received
        if self.changeover.mode is not None and self.changeover.settled(now_s):
            return self.changeover.mode
        local = datetime.fromtimestamp(now_s, self.timezone)
        return calendar_mode((local.month, local.day), *self._cooling_season)

    def history(self, t0_s: int) -> GridHistory:
        rows = [self._history.get(t0_s - k * BASE_PERIOD_S)
                for k in range(self.history_periods)][::-1]
        arrays = {n: np.array([math.nan if r is None else getattr(r, n) for r in rows])
                  for n in ("room_temperature", "neighbor_temperature", "ambient_temperature",
                            "solar_irradiance")}
        return GridHistory(t0_s, arrays["room_temperature"], arrays["neighbor_temperature"],
                           arrays["ambient_temperature"], arrays["solar_irradiance"])

    # -- the cycle -----------------------------------------------------------------------------
    def run_cycle(self, t0_s: int, now_s: float, row: GridRow | None = None,
                  solve_limit_s: float = math.inf) -> Decision | None:
        """The control cycle of grid instant ``t0_s``; None if that instant was already run.

        ``row``: the instant's measurement row as the site's wake-up read it (``Runtime``
        reads every room's row before deciding any: the rooms decide in turn, and the readings a
        late room's row needs may have left ``inputs`` by its turn); None reads it now.
        ``solve_limit_s``: the solve's time limit if below the room's ``solve_time_limit_s``
        (the room's share of the site's cycle budget), wall s.
        """
        started = self._wall()
        with self._lock:
            if self.last_cycle_s is not None and t0_s <= self.last_cycle_s:
                return None
            self.last_cycle_s = t0_s
            self._restored_until_s = -math.inf
            if row is None:
                row = self.inputs.grid_row(t0_s)
            self._history[t0_s] = row
            keep = self.history_periods * BASE_PERIOD_S
            for old in [t for t in self._history if t <= t0_s - keep]:
                del self._history[old]
            for old in [t for t in self._mpc_cycles if t < t0_s - WINDOW_S]:
                del self._mpc_cycles[old]
            for old in [t for t in self._one_step if t < t0_s - WINDOW_S]:
                del self._one_step[old]
            for old in [t for t in self._applied if t < t0_s - self._applied_s]:
                del self._applied[old]
            self._expire_override(now_s)
            self._feed_changeover(now_s)
            shadow_model = None
            self._sample_swing(t0_s, now_s)
            if self.commissioning is not None:
                self.commissioning.sync(now_s)
                shadow_model = self.commissioning.shadow_model()
            problems = tuple(self.inputs.problems(now_s))
            snapshot = Snapshot(
                time_s=t0_s, history=self.history(t0_s),
                room_temperature_c=self.inputs.fresh_value("room_temperature", now_s),
                forecast=self.inputs.forecast(now_s), supply_mode=self.supply_mode(now_s),
                signal_problems=problems,
                override_reason=None if self.override is None else self.override.reason,
                mpc_cycles=tuple(self._mpc_cycles.values()),
                watchdog_holding=self._watchdog_holding,
                one_step_predictions=tuple(self._one_step.values()),
                applied_duties=tuple(self._applied.items()))
            thermostat = copy.copy(self.thermostat)
            # a candidate shadows before the command where no model acts (its plan is the
            # cycle's), after it where one does (its command does not wait for the shadow)
            shadow_first = self.model is None
        decision, thermostat_after, solve_ms = self._decide(snapshot, thermostat, solve_limit_s)
        shadow = None
        if shadow_model is not None and shadow_first:
            shadow = self._shadow(snapshot, shadow_model, solve_limit_s)
        with self._lock:
            if thermostat_after is not None:
                self.thermostat = thermostat_after
            else:  # hung or failed: the shell's own thermostat decides
                decision = self._thermostat_decision(snapshot, decision.kind, decision.reason)
            self._exciting = False
            if self.commissioning is not None and decision.kind is DecisionKind.NO_MODEL:
                decision = self._commissioning_decision(snapshot, decision, shadow)
            was_watchdog = self.kind is DecisionKind.COMFORT_WATCHDOG
            self.kind, self.mode, self.reason = decision.kind, decision.mode, decision.reason
            self.degraded = decision.degraded
            if decision.plan is not None:
                self.plan = decision.plan
            self._remember_watchdog(t0_s, decision.kind, decision.duty, decision.plan)
            self._remember_prediction(decision.kind, decision.plan)
            self.last_solve_ms = solve_ms
            period = (self._pulse_period_s() if decision.mode == "mpc" or self._exciting
                      else THERMOSTAT_PERIOD_S)
            command = self._publish(decision.duty, decision.mode, period, now_s)
            self._pulse_window = (t0_s, decision.duty, period)
            self._applied[t0_s] = decision.duty
            self.metrics.cycles.labels(self.name).inc()
            if decision.kind.is_fallback:
                self.metrics.fallbacks.labels(self.name, decision.kind.value).inc()
            elif decision.kind is DecisionKind.FLOOR:
                self.metrics.floors.labels(self.name).inc()
            self.metrics.cycle_seconds.observe(self._wall() - started)
            record = DecisionRecord(
                self.name, t0_s, decision.kind.value, decision.reason, decision.duty,
                command.seq, None if decision.plan is None else decision.plan.solver,
                None if decision.plan is None else decision.plan.status, solve_ms,
                decision.degraded, decision.plan)
            try:
                self.store.record_cycle(self.name, row, record)
                self.store_error = None
            except StoreError as exc:
                self._store_failed("record_cycle", exc)
            self._publish_status(now_s)
        if self.commissioning is not None:
            if shadow_model is not None and not shadow_first:
                shadow = self._shadow(snapshot, shadow_model, solve_limit_s)
            with self._lock:
                tripped = decision.kind is DecisionKind.COMFORT_WATCHDOG and not was_watchdog
                usable = None if shadow is None else (
                    shadow.plan is not None
                    and shadow.kind in (DecisionKind.MPC, DecisionKind.FLOOR))
                self.commissioning.after_cycle(t0_s, now_s, usable, tripped)
        return decision

    def _cycle_settings(self, supply: str, version: str | None = None) -> DecisionSettings:
        """The decision settings of a cycle in ``supply``: the room's, with the capacity the
        version acting (or ``version``) estimated from the site's data where commissioning has
        one."""
        settings = self.decision_settings
        capacity = self.max_heat_kwh(supply, version)
        if capacity != settings.mpc.max_heat_kwh:
            settings = replace(settings, mpc=replace(settings.mpc, max_heat_kwh=capacity))
        return settings

    def max_heat_kwh(self, supply: str, version: str | None = None) -> float:
        """The panels' capacity in ``supply`` the MPC plans with, kWh per 20 minutes: the
        room's setting, or the estimate of the acting version (or ``version``) where
        commissioning has one."""
        c = self.commissioning
        if c is None:
            return self.settings.max_heat_kwh
        estimate = c.capacity_kwh(version or c.state.live, supply)
        return self.settings.max_heat_kwh if estimate is None else estimate

    def _shadow(self, snapshot: Snapshot, model: RoomModel, solve_limit_s: float
                ) -> Decision:
        """The candidate's decision on the cycle's snapshot, without acting (its own copy of
        the thermostat; no override, watchdog or floor judges it)."""
        quiet = replace(snapshot, override_reason=None, mpc_cycles=(), watchdog_holding=False,
                        one_step_predictions=())
        base = self._cycle_settings(snapshot.supply_mode, None if self.commissioning is None
                                    else self.commissioning.state.candidate)
        limit = min(solve_limit_s, base.mpc.time_limit_s)
        settings = replace(base, watchdog=None, floor_band=None, offset=None,
                           mpc=replace(base.mpc, time_limit_s=limit))
        thermostat = copy.copy(self.thermostat)
        future = _on_thread(f"shadow-{self.name}", lambda: decide(quiet, model, settings,
                                                                  thermostat))
        try:
            return future.result(timeout=limit + SOLVE_GRACE_S)
        except FutureTimeout:
            return Decision(DecisionKind.TIMEOUT, 0.0, "shadow: no decision in time")
        except Exception as exc:
            log.exception("room %s: the shadow decision raised", self.name)
            return Decision(DecisionKind.ERROR, 0.0, f"shadow: {type(exc).__name__}")

    def _thermostat_mean_ready(self) -> bool:
        """The thermostat's mean duty spans THERMOSTAT_MEAN_S of its minutes (since the
        start or a restart): before, the excitation would move around a guess."""
        return self._thermostat_minutes * THERMOSTAT_PERIOD_S >= THERMOSTAT_MEAN_S

    def _excitation_duty(self, room_c: float, time_s: float) -> float | None:
        """The excitation's duty at ``time_s`` around the thermostat's mean, where the room
        (``room_c``, C) is inside the band with its margins; else None, and the thermostat
        decides. Sets whether the excitation is in charge."""
        excitation = None if self.commissioning is None else self.commissioning.excitation
        self._exciting = (excitation is not None and self._thermostat_mean_ready()
                          and excitation.inside(room_c, time_s, self.band))
        if not self._exciting:
            return None
        assert excitation is not None
        return excitation.duty(time_s, self._thermostat_mean)

    def _commissioning_decision(self, snapshot: Snapshot, thermostat_decision: Decision,
                                shadow: Decision | None) -> Decision:
        """A commissioning cycle: the excitation's level where the room is inside the band
        with its margin, else the thermostat's duty; with a candidate in shadow, its plan and
        how it solved go with the cycle."""
        assert self.commissioning is not None
        excitation = self.commissioning.excitation
        kind = DecisionKind.COMMISSIONING if shadow is None else DecisionKind.SHADOW
        room_c = snapshot.room_temperature_c
        excited = self._excitation_duty(room_c, snapshot.time_s)
        if excited is not None:
            assert excitation is not None
            duty = excited
            why = (f"excitation level {excitation.level(snapshot.time_s):.2f}, duty {duty:.2f} "
                   f"around the thermostat's {self._thermostat_mean:.2f} ({room_c:.2f} C, at "
                   f"least {excitation.margin_k:g} K inside the band)")
        elif excitation is None:
            duty, why = thermostat_decision.duty, "the thermostat records (excitation off)"
        elif not self._thermostat_mean_ready():
            duty, why = thermostat_decision.duty, (
                f"the thermostat keeps the band while its mean duty is measured "
                f"({self._thermostat_minutes * THERMOSTAT_PERIOD_S / 3600:.1f} of "
                f"{THERMOSTAT_MEAN_S / 3600:g} h)")
        elif math.isfinite(room_c):
            duty, why = thermostat_decision.duty, (
                f"the thermostat keeps the band ({room_c:.2f} C, within "
                f"{excitation.margin_k:g} K of its edge or outside)")
        else:
            duty, why = thermostat_decision.duty, "the thermostat (no fresh room temperature)"
        head = self.commissioning.state.reason.split(";")[0]
        plan = None
        if shadow is not None:
            candidate = self.commissioning.state.candidate
            why += f"; {candidate} in shadow: {shadow.reason}"
            plan = shadow.plan
        return Decision(kind, duty, f"{head}; {why}"[:400], plan)

    def _decide(self, snapshot: Snapshot, thermostat: Thermostat, solve_limit_s: float = math.inf
                ) -> tuple[Decision, Thermostat | None, float | None]:
        """The decision step on a thread of its own, with a hard time limit: the solve's own
        (the room's ``solve_time_limit_s``, or ``solve_limit_s`` if less) plus a grace."""
        self._abandoned = [f for f in self._abandoned if not f.done()]
        if len(self._abandoned) >= MAX_ABANDONED_SOLVES:
            return (Decision(DecisionKind.BUSY, 0.0, f"busy: {len(self._abandoned)} earlier "
                             "solves still running"), None, None)
        started = self._wall()
        model = self.model
        # its MPC time limit: the room's solve_time_limit_s
        settings = self._cycle_settings(snapshot.supply_mode)
        if solve_limit_s < settings.mpc.time_limit_s:
            settings = replace(settings, mpc=replace(settings.mpc, time_limit_s=solve_limit_s))
        future = _on_thread(f"decide-{self.name}", lambda: (
            decide(snapshot, model, settings, thermostat), thermostat))
        limit = settings.mpc.time_limit_s + SOLVE_GRACE_S
        try:
            decision, after = future.result(timeout=limit)
        except FutureTimeout:
            self._abandoned.append(future)
            log.error("room %s: the decision did not finish within %.1f s; left behind (%d "
                      "running)", self.name, limit, len(self._abandoned))
            return (Decision(DecisionKind.TIMEOUT, 0.0,
                             f"timeout: no decision within {limit:.1f} s"),
                    None, None)
        except Exception as exc:
            log.exception("room %s: the decision step raised", self.name)
            return Decision(DecisionKind.ERROR, 0.0,
                            f"error: {type(exc).__name__}: {exc}"[:200]), \
                None, None
        elapsed_ms = 1000.0 * (self._wall() - started)
        if decision.plan is not None:
            self.metrics.solve_seconds.observe(elapsed_ms / 1000.0)
        return decision, after, elapsed_ms if decision.plan is not None else None

    def _remember_watchdog(self, time_s: int, kind: DecisionKind, duty: float,
                           plan: Plan | None) -> None:
        """What the comfort watchdog needs of a decision: a cycle the MPC decided with a plan,
        in the supply mode its duty acted in (a plan recorded before that mode was recorded is
        not judged), with the MPC's own duty where the safety floor changed it, and whether the
        watchdog holds the room."""
        supply = _acted_in(plan)
        if kind in (DecisionKind.MPC, DecisionKind.FLOOR) and supply is not None:
            if kind is DecisionKind.FLOOR and plan is not None and plan.u_kwh:
                # judged on the MPC's own first move: the floor covering for it does not clear it
                duty = duty_from_heat(float(plan.u_kwh[0]), supply, self.max_heat_kwh(supply))
            self._mpc_cycles[time_s] = MpcCycle(time_s, duty, supply)
            self._watchdog_holding = False
        elif kind is DecisionKind.COMFORT_WATCHDOG:
            self._watchdog_holding = True

    def _remember_prediction(self, kind: DecisionKind, plan: Plan | None) -> None:
        """A plan's first-step prediction, where its first move was what went out (the MPC
        decided, not the floor or a fallback)."""
        if kind is DecisionKind.MPC and plan is not None:
            prediction = one_step_prediction(plan)
            if prediction is not None:
                self._one_step[prediction.time_s] = prediction

    def _thermostat_decision(self, snapshot: Snapshot, kind: DecisionKind,
                             reason: str) -> Decision:
        duty = self._thermostat_duty(snapshot.time_s, snapshot.room_temperature_c,
                                     snapshot.supply_mode)
        return Decision(kind, duty, reason)

    # -- training jobs (service.trainer) ---------------------------------------------------
    def training_due(self, now_s: float) -> bool:
        """A commissioned room whose next training job should start now, with enough data."""
        with self._lock:
            c = self.commissioning
            return (c is not None and c.training_due(now_s)
                    and c.data_days(now_s) >= c.settings.min_days)

    def live_version(self) -> str | None:
        with self._lock:
            return None if self.commissioning is None else self.commissioning.state.live

    def promote(self, version: str, actor: str, now_s: float, force: bool = False) -> None:
        """An operator makes ``version`` live (:meth:`RoomCommissioning.promote`); ConfigError
        for a room that does not commission itself, or a version that cannot be."""
        with self._lock:
            if self.commissioning is None:
                raise ConfigError(f"room {self.name} runs the models of its settings")
            self.commissioning.promote(version, now_s, actor, force)

    def rollback(self, actor: str, now_s: float) -> None:
        with self._lock:
            if self.commissioning is None:
                raise ConfigError(f"room {self.name} runs the models of its settings")
            self.commissioning.rollback(now_s, actor)

    def training_finished(self, result: dict[str, Any] | None, failure: str | None,
                          now_s: float) -> None:
        """A training job's result (or why it failed) reaches the room's lifecycle."""
        with self._lock:
            if self.commissioning is not None:
                self.commissioning.job_finished(result, failure, now_s)
                outcome = ("failed" if failure is not None else "accepted"
                           if self.commissioning.state.phase == "shadow" else "rejected")
                self.metrics.training_jobs.labels(self.name, outcome).inc()

    # -- every minute --------------------------------------------------------------------------
    def run_minute(self, t_s: int, now_s: float) -> None:
        """Fallback duties: hand over on stale signals, run the thermostat, expire overrides."""
        with self._lock:
            self._expire_override(now_s)
            self._feed_changeover(now_s)
            if self.mode == "mpc":
                problems = self.inputs.problems(now_s)
                if problems and not self._restored_command_holds(now_s):
                    self.kind = DecisionKind.SIGNALS
                    self.mode, self.reason = self.kind.mode, "signals: " + "; ".join(problems)
                    self.metrics.fallbacks.labels(self.name, self.kind.value).inc()
                    log.warning("room %s: thermostat takes over: %s", self.name, self.reason)
                else:
                    floor = None if problems else self._floor_between_cycles(t_s, now_s)
                    if floor is None:
                        return
                    self.kind, self.mode, self.reason = DecisionKind.FLOOR, "thermostat", floor
                    self.metrics.floors.labels(self.name).inc()
                    log.info("room %s: %s", self.name, floor)
            room_c = self.inputs.fresh_value("room_temperature", now_s)
            supply = self.supply_mode(now_s)
            duty = self._thermostat_duty(t_s, room_c, supply)
            self._thermostat_minutes += 1
            self._thermostat_mean += (duty - self._thermostat_mean) * max(
                1.0 / self._thermostat_minutes, THERMOSTAT_PERIOD_S / THERMOSTAT_MEAN_S)
            self._exciting = False
            if supply != "off" and self.kind in (DecisionKind.COMMISSIONING,
                                                 DecisionKind.SHADOW):
                excited = self._excitation_duty(room_c, t_s)
                duty = duty if excited is None else excited
            period = (self._pulse_period_s() if self._exciting
                      else THERMOSTAT_PERIOD_S)
            window = self._pulse_window
            if window is not None and not (period == window[2]
                                           and abs(duty - window[1]) <= SAMPLE_DUTY_DRIFT):
                self._pulse_window = None  # another command drove the valve
            self._publish(duty, "thermostat", period, now_s)
            self._publish_status(now_s)

    def _pulse_period_s(self) -> int:
        """The pulse period of the room's valve commands now, s."""
        if self.commissioning is not None:
            return self.commissioning.pulse_period_s()
        return self.settings.pwm_period_s

    def _sample_swing(self, t0_s: int, now_s: float) -> None:
        """The control period before ``t0_s`` as a swing sample, where one command drove the
        valve throughout it (models.control.pulse): the excitation's, or the thermostat's
        holding the valve shut or open, while a commissioned room measures its pulse; the
        MPC's or the thermostat's in a room of hand-placed models (its pulse watch)."""
        window, self._pulse_window = self._pulse_window, None
        measuring = (self.commissioning.measuring_pulse() if self.commissioning is not None
                     else self.pulse_watch is not None)
        if window is None or window[0] != t0_s - BASE_PERIOD_S or not measuring:
            return
        start_s, duty, period_s = window
        readings = self.inputs.readings("room_temperature", start_s, t0_s)
        swing_k = detrended_swing_k([r.ts_s for r in readings], [r.value for r in readings])
        if not math.isfinite(swing_k):
            return
        sample = SwingSample(period_s, duty, swing_k)
        if self.commissioning is not None:
            self.commissioning.record_swing(sample, now_s)
        elif self.pulse_watch is not None:
            self.pulse_watch.record(sample, now_s)

    def _floor_between_cycles(self, t_s: int, now_s: float) -> str | None:
        """The safety floor between two cycles: why the thermostat takes the room until the
        next cycle, or None. It does when the fresh room temperature is outside the band on
        the side the supply acts on (the thermostat opens the valve), or on the other side
        while the MPC's command in force opens the valve in the coming minute (the thermostat
        closes it: its closing threshold lies inside the band)."""
        band = self.decision_settings.floor_band
        if band is None:
            return None
        room_c = self.inputs.fresh_value("room_temperature", now_s)
        supply = self.supply_mode(now_s)
        acting_edge, other_edge = band_excursion(room_c, t_s, supply, band)
        if acting_edge is not None:
            return (f"floor: {room_c:.2f} C {acting_edge}; the thermostat keeps the room until "
                    f"the next cycle")
        command = self.last_command
        if other_edge is None or command is None or command.mode != "mpc":
            return None
        if pwm_open_fraction(command.duty, command.period_s, t_s, t_s + 60) <= 0.0:
            return None
        return (f"floor: {room_c:.2f} C {other_edge} in {supply} with the valve open; the "
                f"thermostat closes it until the next cycle")

    def _thermostat_duty(self, t_s: int, room_c: float, supply: SupplyState) -> float:
        if supply == "off":
            return 0.0
        if math.isfinite(room_c):
            self._last_fresh_room_s = t_s
        elif t_s - self._last_fresh_room_s > BASE_PERIOD_S:
            return 0.0  # no room temperature for a period: close the valve
        return self.thermostat.step(room_c, t_s, supply_mode=supply)

    def _feed_changeover(self, now_s: float) -> None:
        reading = self.inputs.latest("ambient_temperature")
        if reading is not None:
            self.changeover.update(reading.value, reading.ts_s)

    # -- override ------------------------------------------------------------------------------
    def set_override(self, reason: str, until_s: float | None, actor: str, now_s: float) -> None:
        """Force the thermostat until ``until_s`` (or until ended); recorded and audited. The
        store's write and the room's state change together under the room's lock, so concurrent
        sets and ends leave the store and the running room agreeing."""
        override = Override(self.name, now_s, until_s, reason, actor)
        with self._lock:
            self.store.set_override(override, now_s)  # StoreError: refused, the caller says so
            self.override = override
            self.kind = DecisionKind.OVERRIDE
            self.mode, self.reason = "thermostat", f"override: {reason}"
            self.run_minute(int(now_s // 60) * 60, now_s)

    def clear_override(self, actor: str, now_s: float, event: str = "override ended") -> bool:
        """End the override (recorded and audited, atomic with the room's state as
        :meth:`set_override`); whether there was one."""
        with self._lock:
            ended = self.store.clear_override(self.name, now_s, event, actor)
            had = self.override is not None
            self.override = None
            if had:
                self.reason = f"{event}; the next cycle decides"
                self._publish_status(now_s)
        return ended or had

    def _expire_override(self, now_s: float) -> None:
        o = self.override
        if o is not None and o.until_s is not None and now_s >= o.until_s:
            try:
                self.clear_override("expiry", now_s, "override expired")
            except StoreError as exc:
                self._store_failed("clear_override", exc)
                self.override = None

    # -- output --------------------------------------------------------------------------------
    def observe_command(self, command: ValveCommandPayload) -> str | None:
        """A valve command of this room seen on the broker (the retained one after a restart,
        or our own echo): numbering goes on above its seq where this controller could have sent
        it, expired or not (numbers must never repeat). Returns None where it was taken, else
        ``"unknown_seq"`` (only noted). Called on the MQTT network thread, so it takes no lock
        (a cycle may hold the room's for seconds): it only raises a floor that the next command
        reads; the network thread is its only writer."""
        self.command_seen.set()
        seq = command.seq
        if seq >= self._seq_committed_end + SEQ_TRUST_WINDOW:
            log.warning("room %s: a valve command with seq %d is on the broker, far above the "
                        "numbers this controller hands out (%d); not taken as the seq floor",
                        self.name, seq, self._seq_committed_end)
            return "unknown_seq"
        if seq + 1 <= self._seq_floor:
            return None
        self._seen_command = command
        self._seq_floor = seq + 1
        if seq >= self._seq_next:
            log.info("room %s: the broker holds command seq %d; numbering goes on from %d",
                     self.name, seq, seq + 1)
        return None

    def _next_seq(self) -> int:
        floor = self._seq_floor
        if floor > self._seq_next:
            self._seq_next = floor
        if self._seq_next >= self._seq_end:
            try:
                self._seq_next, self._seq_end = self.store.reserve_seq(
                    self.name, at_least=self._seq_next)
                self._seq_committed_end = self._seq_end
            except StoreError as exc:  # keep counting; the broker's retained command floors it
                self._store_failed("reserve_seq", exc)
                self._seq_end = self._seq_next + 1
        seq = self._seq_next
        self._seq_next += 1
        return seq

    def _publish(self, duty: float, mode: str, period_s: int, now_s: float) -> PublishedCommand:
        """Publish ``duty`` with pulse-width period ``period_s``. An MPC command stays valid for
        two cycles (it is renewed every cycle), a thermostat command (the excitation's too,
        whatever its period) for two minutes (it is renewed every minute)."""
        if not (math.isfinite(duty) and 0.0 <= duty <= 1.0):  # never a bad valve command
            log.error("room %s: refusing to publish duty %r; publishing 0", self.name, duty)
            duty = 0.0
        ts = int(now_s)
        if self.last_command is not None and ts < self.last_command.time_s:
            ts = self.last_command.time_s  # never a timestamp before the last command's
        seq = self._next_seq()
        renewal_s = BASE_PERIOD_S if mode == "mpc" else THERMOSTAT_PERIOD_S
        valid_until = ts + 2 * renewal_s
        payload = valve_command_payload(duty, period_s, mode, seq, ts, valid_until)
        queued = self.publisher.publish_command(self.topics, payload,
                                                command_expiry_s(renewal_s, self.speed))
        if not queued:
            self.metrics.publish_failures.labels(self.name).inc()
        self.metrics.commands.labels(self.name, mode).inc()
        self.metrics.duty.labels(self.name).set(duty)
        self.last_command = PublishedCommand(ts, duty, mode, period_s, seq, valid_until, queued)
        return self.last_command

    def _publish_status(self, now_s: float) -> None:
        c = self.last_command
        body = {
            "state": "online", "mode": self.mode, "reason": self.reason,
            "ts": format_utc(now_s), "availability_topic": self.availability_topic,
            "degraded": self.degraded,
            "last_cycle": None if c is None else {
                "ts": format_utc(c.time_s), "duty": c.duty, "seq": c.seq, "mode": c.mode,
                "solve_time_ms": self.last_solve_ms},
        }
        self.publisher.publish_status(self.topics, json.dumps(body, allow_nan=False).encode())

    def _store_failed(self, operation: str, exc: Exception) -> None:
        self.store_error = f"{operation}: {exc}"
        if self.store.pending_cycles:
            self.store_error += f"; {self.store.pending_cycles} cycles kept to write later"
        self.metrics.store_errors.labels(operation).inc()
        log.error("room %s: store failed in %s: %s", self.name, operation, exc)

    # -- what an operator sees -----------------------------------------------------------------
    def energy_today(self, now_s: float) -> EnergyToday:
        """Thermal energy of the panels since local midnight (the site's time zone), kWh.

        The sum of the ``heat_energy`` of the 20-minute grid rows after midnight up to the last
        cycle (each row holds the energy metered over the period that ends at it), split by
        sign: ``cooling_kwh`` and ``heating_kwh`` are both >= 0. ``periods`` counts the rows
        with a reading (0 where the gateway meters no energy).
        """
        midnight_s = local_midnight_s(now_s, self.timezone)
        with self._lock:
            values = [r.heat_energy for t, r in self._history.items()
                      if midnight_s < t <= now_s and math.isfinite(r.heat_energy)]
            last = max((t for t in self._history if midnight_s < t <= now_s), default=None)
        return EnergyToday(since=sim_datetime(midnight_s), until=sim_datetime(last),
                           cooling_kwh=round(sum(max(0.0, -e) for e in values), 6),
                           heating_kwh=round(sum(max(0.0, e) for e in values), 6),
                           periods=len(values))

    def status(self, now_s: float, next_cycle_s: float | None) -> RoomStatus:
        """The room at ``now_s`` as an operator sees it (``GET /status``), taken under the
        room's lock; ``next_cycle_s``: when the scheduler runs the next cycle, if it runs."""
        with self._lock:
            ages = self.inputs.ages(now_s)
            signals = {}
            for name, age in ages.items():
                latest = self.inputs.latest(name)
                max_age = self.inputs.max_age(name)
                interval = self.inputs.interval_s(name)
                signals[name] = SignalPublic(
                    value=None if latest is None else latest.value,
                    age_s=None if age is None else round(age, 1),
                    max_age_s=max_age, fresh=age is not None and age <= max_age,
                    interval_s=None if interval is None else round(interval, 1),
                    learned=self.inputs.learned(name))
            f_age = self.inputs.forecast_age_s(now_s)
            signals["forecast"] = SignalPublic(
                value=None, age_s=None if f_age is None else round(f_age, 1),
                max_age_s=self.inputs.forecast_max_age_s,
                fresh=f_age is not None and f_age <= self.inputs.forecast_max_age_s)
            c = self.last_command
            return RoomStatus(
                room=self.name,
                mode=self.mode,
                kind=None if self.kind is None else self.kind.value,
                reason=self.reason,
                degraded=self.degraded,
                supply_mode=self.supply_mode(now_s),
                model_loaded=self.model is not None,
                override=None if self.override is None else OverridePublic.of(self.override),
                signals=signals,
                plan=self.plan,
                last_command=None if c is None else CommandPublic(
                    ts=sim_datetime(c.time_s), duty=c.duty, mode=c.mode, period_s=c.period_s,
                    seq=c.seq, valid_until=sim_datetime(c.valid_until_s), queued=c.queued),
                last_cycle=sim_datetime(self.last_cycle_s),
                next_cycle=sim_datetime(next_cycle_s),
                energy_today=self.energy_today(now_s),
                store_error=self.store_error,
                topics={"base": self.topics.base, "valve_command": self.topics.valve_command,
                        "status": self.topics.controller_status,
                        "availability": self.availability_topic},
                lifecycle=self._lifecycle_public(),
                pulse_swing=None if self.pulse_watch is None else PulseSwingPublic.of(
                    self.pulse_watch.report()),
            )

    def _lifecycle_public(self) -> LifecyclePublic | None:
        if self.commissioning is None:
            return None
        state, excitation = self.commissioning.state, self.commissioning.excitation
        return LifecyclePublic(
            phase=state.phase, since=sim_datetime(state.since_s), reason=state.reason,
            live=state.live, candidate=state.candidate, previous=state.previous,
            training_due=sim_datetime(state.training_due_s),
            shadow_cycles=state.shadow_cycles,
            excitation_seed=None if excitation is None else excitation.seed,
            pulse_period_s=self._pulse_period_s(),
            pulse=self.commissioning.pulse_text())


def _swing_of(watch: PulseWatch) -> Callable[[], float]:
    """The gauge of a room's measured pulse swing, K (NaN while not measured)."""
    return lambda: watch.report().swing_k


def local_midnight_s(now_s: float, timezone: ZoneInfo) -> int:
    """The last local midnight at or before ``now_s`` in ``timezone``, UTC epoch seconds."""
    local = datetime.fromtimestamp(now_s, timezone)
    return int(local.replace(hour=0, minute=0, second=0, microsecond=0).timestamp())
