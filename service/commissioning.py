"""One commissioned room's lifecycle around its controller: state, models, shadow verdicts.

:class:`RoomCommissioning` keeps the room's :class:`service.lifecycle.Lifecycle` in the store
(every change audited), loads the live and the candidate versions from the registry, says what
acts (:meth:`acting_model`) and what shadows (:meth:`shadow_model`), counts the candidate's
shadow cycles, and at the end of the shadow judges it on the shadow period's readings with the
gate's rule (:func:`shadow_verdict`). A change an operator made in the store (``icnn-mpc
models``, the REST API) is picked up at the next cycle (:meth:`sync`). Thread-safety is the
controller's: every call is made under its room lock.
"""

from __future__ import annotations

import logging
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.control.decision import RoomModel
from models.control.excitation import Excitation
from models.control.horizon import ONE_MODEL_STEPS, parse_steps
from models.control.pulse import (
    PulseChoice,
    SwingSample,
    choose_pulse_period,
    measuring_period_s,
    pulsing_counts,
    samples_from_doc,
    samples_to_doc,
    steady_count,
)
from models.errors import ConfigError, DataError
from models.icnn import gate
from models.icnn.dataset import MeasurementTable, to_base_grid
from models.icnn.features import BaseGrid
from models.timebase import BASE_PERIOD_S, SECONDS_PER_DAY
from service.config import RoomSettings
from service.lifecycle import Lifecycle
from service.modelfiles import load_models
from service.registry import Registry, Version
from service.store import GridRow, Store, StoreError

log = logging.getLogger(__name__)

#: readings before the shadow period that its rollouts may read as history, s
SHADOW_HISTORY_S = 2 * SECONDS_PER_DAY
#: grid rows a commissioned room keeps in memory: two days, more than any form it trains
#: reads (the "mass" features' 36 hours), so a candidate plans from its first cycle
HISTORY_PERIODS = 2 * SECONDS_PER_DAY // BASE_PERIOD_S
#: the state table's key of the pulse-period evidence
PULSE_KEY = "pulse"
#: swing samples kept (the latest), enough for each period's median many times over
MAX_PULSE_SAMPLES = 600


def excitation_of(room: RoomSettings) -> Excitation | None:
    """The room's excitation, or None where it is off; the seed is the room's setting or a
    checksum of its name."""
    c = room.commissioning
    if not c.excitation:
        return None
    seed = c.excitation_seed
    if seed is None:
        seed = zlib.crc32(room.name.encode("utf-8"))
    return Excitation(seed, margin_k=c.excitation_margin_k)


def grid_of(rows: list[GridRow], source: str) -> BaseGrid | None:
    """The base grid of stored readings, or None where they do not make one."""
    if len(rows) < 2:
        return None
    def column(name: str) -> NDArray[np.float64]:
        return np.array([getattr(r, name) for r in rows], dtype=np.float64)

    try:
        table = MeasurementTable(
            time_s=np.array([r.time_s for r in rows], dtype=np.float64),
            room_temperature_c=column("room_temperature"),
            neighbor_temperature_c=column("neighbor_temperature"),
            ambient_temperature_c=column("ambient_temperature"),
            solar_irradiance_w_m2=column("solar_irradiance"),
            heat_energy_kwh=column("heat_energy"), source=source)
        return to_base_grid(table).grid
    except (DataError, ValueError):
        return None


@dataclass(frozen=True)
class ShadowVerdict:
    passed: bool
    reason: str
    report: dict[str, Any] | None


def shadow_verdict(candidate: RoomModel, live: RoomModel | None, grid: BaseGrid | None,
                   shadow_hours: float, cycles: int, failures: int, max_failure_share: float
                   ) -> ShadowVerdict:
    """The candidate's shadow judged: its solves gave a usable plan in all but at most
    ``max_failure_share`` of its ``cycles``, and its finest model passes the gate over the
    last ``shadow_hours`` of ``grid`` (the readings of the shadow, with history before),
    against persistence and the live model of the same step."""
    if cycles == 0:
        return ShadowVerdict(False, "no shadow cycle ran", None)
    if failures > max_failure_share * cycles:
        return ShadowVerdict(False, f"{failures} of {cycles} shadow cycles without a usable "
                             f"plan", None)
    if grid is None:
        return ShadowVerdict(False, "no readings of the shadow period", None)
    model = candidate.horizon.steps[0].model
    rival = None
    if live is not None:
        rival = next((s.model for s in live.horizon.steps
                      if s.model.step_minutes == model.step_minutes), None)
    report = gate.judge(model, grid, gate.GateSettings(holdout_days=shadow_hours / 24.0),
                        rival)
    what = report.reason.replace("accepted: ", "").replace("rejected: ", "")
    return ShadowVerdict(report.accepted, f"shadow {what}", report.to_dict())


class RoomCommissioning:
    """The lifecycle of one room (module docstring)."""

    def __init__(self, room: RoomSettings, store: Store, registry: Registry) -> None:
        self.room = room
        self.settings = room.commissioning
        self.store = store
        self.registry = registry
        self.excitation = excitation_of(room)
        self.state = Lifecycle.start(0)
        self.live_model: RoomModel | None = None
        self.candidate_model: RoomModel | None = None
        self._loaded: tuple[str | None, str | None] = (None, None)
        self._reports: dict[str, dict[str, Any]] = {}
        #: the excitation's swing samples and the pulse period chosen from them
        self.pulse_samples: list[SwingSample] = []
        self.pulse_choice: PulseChoice | None = None

    # -- state -------------------------------------------------------------------------------
    def restore(self, now_s: float) -> None:
        """The stored state, or a new commissioning one stored now. Where the store cannot be
        read, the room commissions in memory and the next cycle reads again (:meth:`sync`),
        so a passing failure never overwrites a stored live model."""
        try:
            stored = self._stored()
        except StoreError as exc:
            log.error("room %s: reading the lifecycle failed: %s; commissioning until it can "
                      "be read", self.room.name, exc)
            self.state = Lifecycle.start(int(now_s))
            return
        self._restore_pulse()
        if stored is None:
            seed = None if self.excitation is None else self.excitation.seed
            self.change(Lifecycle.start(int(now_s)), now_s, "controller",
                        extra=f"excitation seed {seed}" if seed is not None else
                        "excitation off")
        else:
            self.state = stored
            self._load_models(now_s)

    def _stored(self) -> Lifecycle | None:
        """The stored state; None where none is stored or it cannot be read as one (logged).
        Raises StoreError where the store fails."""
        doc = self.store.lifecycle(self.room.name)
        if doc is None:
            return None
        try:
            return Lifecycle.from_dict(doc)
        except ValueError as exc:
            log.error("room %s: %s; commissioning starts anew", self.room.name, exc)
            return None

    def sync(self, now_s: float) -> None:
        """Adopt a change made in the store by someone else (an operator's promotion)."""
        try:
            stored = self._stored()
        except StoreError as exc:
            log.error("room %s: reading the lifecycle failed: %s", self.room.name, exc)
            return
        if stored is not None and stored != self.state:
            log.info("room %s: lifecycle changed in the store: %s", self.room.name,
                     stored.reason)
            self.state = stored
            self._load_models(now_s)

    def change(self, new: Lifecycle, now_s: float, actor: str, extra: str = "") -> None:
        """Store ``new`` with an audit event, then load the versions it names."""
        reason = new.reason + (f"; {extra}" if extra else "")
        try:
            self.store.set_lifecycle(self.room.name, new.to_dict(), now_s,
                                     f"lifecycle {new.phase}", reason, actor)
        except StoreError as exc:  # the room goes on in memory; the next change stores it
            log.error("room %s: storing the lifecycle failed: %s", self.room.name, exc)
        if new.phase != self.state.phase or new.reason != self.state.reason:
            log.info("room %s: %s", self.room.name, reason)
        self.state = new
        self._load_models(now_s)

    # -- the pulse period --------------------------------------------------------------------
    def _restore_pulse(self) -> None:
        try:
            doc = self.store.state_doc(self.room.name, PULSE_KEY)
        except StoreError as exc:
            log.error("room %s: reading the pulse evidence failed: %s", self.room.name, exc)
            return
        if doc is None:
            return
        try:
            self.pulse_samples = samples_from_doc(doc.get("samples", []))[-MAX_PULSE_SAMPLES:]
            chosen = doc.get("chosen")
            if chosen is not None:
                self.pulse_choice = PulseChoice(
                    int(chosen["period_s"]),
                    {int(p): float(v) for p, v in chosen.get("swing_k", {}).items()},
                    {int(p): int(n) for p, n in chosen.get("samples", {}).items()},
                    str(chosen.get("reason", "")))
        except (TypeError, ValueError, KeyError, AttributeError) as exc:
            log.error("room %s: the stored pulse evidence is unreadable (%s); measured anew",
                      self.room.name, exc)
            self.pulse_samples, self.pulse_choice = [], None

    def measuring_pulse(self) -> bool:
        """The excitation pulses at each candidate period in turn: commissioning, with two
        candidates or more, and no period chosen yet."""
        return (self.pulse_choice is None and self.settings.measures_pulse()
                and self.state.phase == "commissioning")

    def pulse_period_s(self) -> int:
        """The pulse period of the room's valve commands now, s: the chosen one, else the
        candidate being measured, else ``pwm_period_s``."""
        if self.pulse_choice is not None:
            return self.pulse_choice.period_s
        if self.measuring_pulse():
            return measuring_period_s(self.pulse_samples, self.settings.pulse_periods_s)
        return self.room.pwm_period_s

    def record_swing(self, sample: SwingSample, now_s: float) -> None:
        """Keep a swing sample of the excitation and choose the period once the samples
        suffice (stored, and audited when chosen)."""
        if not self.measuring_pulse():
            return
        self.pulse_samples = [*self.pulse_samples, sample][-MAX_PULSE_SAMPLES:]
        c = self.settings
        self.pulse_choice = choose_pulse_period(self.pulse_samples, c.pulse_periods_s,
                                                c.pulse_swing_k, c.pulse_min_samples)
        doc: dict[str, Any] = {"samples": samples_to_doc(self.pulse_samples)}
        event = None
        if self.pulse_choice is not None:
            choice = self.pulse_choice
            doc["chosen"] = {"period_s": choice.period_s, "reason": choice.reason,
                             "swing_k": {str(p): round(v, 4) for p, v in choice.swing_k.items()},
                             "samples": {str(p): n for p, n in choice.samples.items()}}
            event = "pulse period"
            log.info("room %s: %s", self.room.name, choice.reason)
        try:
            self.store.set_state_doc(self.room.name, PULSE_KEY, doc, now_s, event,
                                     "" if self.pulse_choice is None else
                                     self.pulse_choice.reason, "controller")
        except StoreError as exc:
            log.error("room %s: storing the pulse evidence failed: %s", self.room.name, exc)

    def pulse_text(self) -> str:
        """The pulse period in force and why, for an operator."""
        if self.pulse_choice is not None:
            return self.pulse_choice.reason
        if self.measuring_pulse():
            counts = pulsing_counts(self.pulse_samples, self.settings.pulse_periods_s)
            steady = steady_count(self.pulse_samples)
            need = self.settings.pulse_min_samples
            return ("pulse period being measured: pulsing samples " + ", ".join(
                f"{p} s {n}/{need}" for p, n in counts.items()) + f", steady {steady}/{need}")
        return f"pulses of {self.room.pwm_period_s} s (the setting)"

    # -- models ------------------------------------------------------------------------------
    def load(self, version: str) -> RoomModel:
        """A version of the registry as the MPC's model; ConfigError where it cannot be."""
        found: Version = self.registry.get(self.room.name, version)
        steps = None if self.room.steps is None else parse_steps(self.room.steps)
        if steps is None and len(found.paths) == 1:
            steps = dict(ONE_MODEL_STEPS)
        return load_models(self.room.name, list(found.paths), steps, self.room.solver)

    def _load_models(self, now_s: float) -> None:
        want = (self.state.live, self.state.candidate)
        if want == self._loaded:
            return
        self._loaded = want
        live = candidate = None
        try:
            live = None if want[0] is None else self.load(want[0])
            candidate = None if want[1] is None else self.load(want[1])
        except ConfigError as exc:
            log.error("room %s: %s", self.room.name, exc)
            self.live_model = self.candidate_model = None
            self._loaded = (None, None)
            self.change(Lifecycle("commissioning", int(now_s),
                                  f"commissioning: a version could not be loaded ({exc})"[:300],
                                  previous=self.state.live), now_s, "controller")
            return
        self.live_model, self.candidate_model = live, candidate

    def capacity_kwh(self, version: str | None, supply: str) -> float | None:
        """The panels' capacity in ``supply`` ("cooling" or "heating") that ``version``'s
        training job measured in the site's data (kWh per 20 minutes), where the room's
        ``estimate_capacity`` is on and there is one; else None."""
        if version is None or not self.settings.estimate_capacity:
            return None
        report = self._reports.get(version)
        if report is None:
            try:
                report = self.registry.get(self.room.name, version).report
            except ConfigError:
                report = {}
            self._reports[version] = report
        value = (report.get("capacity_kwh") or {}).get(supply)
        return float(value) if isinstance(value, int | float) and value > 0 else None

    def acting_model(self) -> RoomModel | None:
        """The model that acts: the live one in ``mpc`` and ``shadow``, none in
        ``commissioning``."""
        return None if self.state.phase == "commissioning" else self.live_model

    def shadow_model(self) -> RoomModel | None:
        return self.candidate_model if self.state.phase == "shadow" else None

    # -- the operator ------------------------------------------------------------------------
    def promote(self, version: str, now_s: float, actor: str, force: bool = False) -> None:
        """Make ``version`` the live model now. ConfigError for a version that does not
        exist, cannot be loaded, or was rejected by the gate (unless ``force``)."""
        found = self.registry.get(self.room.name, version)
        if not found.accepted and not force:
            raise ConfigError(f"room {self.room.name}: {version} was rejected by the gate "
                              f"({found.reason[:200]}); promote it with force to override")
        self.load(version)
        self.change(self.state.operator_promoted(version, int(now_s), actor,
                                                 self._retrain_at(now_s)), now_s, actor)

    def rollback(self, now_s: float, actor: str) -> None:
        """Make the previous live version live again. ConfigError where there is none or it
        cannot be loaded."""
        previous = self.state.previous
        if previous is None:
            raise ConfigError(f"room {self.room.name}: no previous version to roll back to")
        self.load(previous)
        self.change(self.state.rolled_back(int(now_s), actor, self._retrain_at(now_s)), now_s,
                    actor)

    def _retrain_at(self, time_s: float) -> int:
        """When a model made live at ``time_s`` is retrained, UTC s."""
        return int(time_s + self.settings.retrain_days * SECONDS_PER_DAY)

    # -- the cycle ---------------------------------------------------------------------------
    def after_cycle(self, t0_s: int, now_s: float, shadow_usable: bool | None,
                    watchdog_tripped: bool) -> None:
        """What a cycle tells the lifecycle: a watchdog trip, a shadow cycle, the end of the
        shadow."""
        state = self.state
        if watchdog_tripped and state.phase == "mpc":
            new = state.tripped(t0_s)
            if new.phase != state.phase:
                self.change(new, now_s, "controller")
                return
            state = new
        if state.phase == "shadow" and shadow_usable is not None:
            state = state.shadowed(shadow_usable)
        if state != self.state:
            self.state = state  # counters: stored with the next change, or now at the end
            self._store_quietly(now_s)
        if state.phase == "shadow" and t0_s - state.since_s >= self.settings.shadow_hours * 3600:
            self._end_shadow(t0_s, now_s)

    def _store_quietly(self, now_s: float) -> None:
        try:
            self.store.set_lifecycle(self.room.name, self.state.to_dict(), now_s, None)
        except StoreError as exc:
            log.error("room %s: storing the lifecycle failed: %s", self.room.name, exc)

    def _end_shadow(self, t0_s: int, now_s: float) -> None:
        state = self.state
        assert self.candidate_model is not None
        since = state.since_s - int(SHADOW_HISTORY_S)
        try:
            rows = self.store.readings(self.room.name, since, t0_s)
        except StoreError as exc:
            log.error("room %s: the shadow's readings: %s", self.room.name, exc)
            return  # judged at the next cycle
        grid = grid_of(rows, f"store of room {self.room.name}")
        verdict = shadow_verdict(self.candidate_model, self.live_model, grid,
                                 self.settings.shadow_hours, state.shadow_cycles,
                                 state.shadow_failures, self.settings.shadow_max_failure_share)
        if verdict.passed:
            self.change(state.promoted(t0_s, verdict.reason, self._retrain_at(t0_s)), now_s,
                        "controller")
        else:
            retry = t0_s + int(self.settings.retry_hours * 3600)
            self.change(state.dropped(t0_s, verdict.reason, retry), now_s, "controller")

    # -- training ----------------------------------------------------------------------------
    def training_due(self, now_s: float) -> bool:
        """A training job should run now: not while a candidate shadows, and not before the
        state's due time; the job itself refuses data shorter than ``min_days``."""
        if self.state.phase == "shadow":
            return False
        due = self.state.training_due_s
        return due is None or now_s >= due

    def data_days(self, now_s: float) -> float:
        """Days of stored room temperatures up to ``now_s`` (0 where the store fails)."""
        try:
            return self.store.count_readings(self.room.name, int(now_s)) * BASE_PERIOD_S \
                / SECONDS_PER_DAY
        except StoreError:
            return 0.0

    def job_finished(self, result: dict[str, Any] | None, failure: str | None,
                     now_s: float) -> None:
        """A training job's printed result (or why it failed): the chosen candidate shadows;
        without one, the next job waits ``retry_hours`` (``retrain_days`` in ``mpc``)."""
        t = int(now_s)
        wait_s = (self.settings.retrain_days * SECONDS_PER_DAY if self.state.phase == "mpc"
                  else self.settings.retry_hours * 3600)
        chosen = None if result is None else result.get("chosen")
        if isinstance(chosen, str):
            for c in result.get("candidates", []) if result else []:
                if c.get("version") == chosen:
                    reason = str(c.get("reason", ""))[:200]
                    break
            else:
                reason = "chosen by the training job"
            self.change(self.state.accepted(chosen, t, reason), now_s, "training job")
            return
        if failure is not None:
            why = f"the training job failed ({failure})"
        else:
            notes = [] if result is None else [str(n) for n in result.get("notes", [])]
            rejected = [] if result is None else [
                f"{c.get('version')} {c.get('reason')}" for c in result.get("candidates", [])]
            why = "no candidate accepted: " + "; ".join(rejected + notes or ["none trained"])
        self.change(self.state.rejected(why[:400], t, t + int(wait_s)), now_s, "training job")
