"""What an operator sees of a room: its state as ``GET /status`` shows it, typed and immutable.

:meth:`service.controller.RoomController.status` builds a :class:`RoomStatus` under the room's
lock; the API returns it as it is, so the fields' names are the keys of the JSON. Times are
aware UTC datetimes in the run's simulated time base (:func:`sim_datetime` of epoch seconds),
temperatures C, energies kWh, ages and periods seconds, duties in [0, 1].
"""

from __future__ import annotations

import math
from datetime import UTC, datetime

from pydantic import BaseModel, ConfigDict, Field

from models.control.decision import Plan
from models.control.pulse import SwingReport
from service.store import Override


def sim_datetime(time_s: float | None) -> datetime | None:
    """Epoch seconds as an aware UTC datetime; None stays None."""
    return None if time_s is None else datetime.fromtimestamp(time_s, tz=UTC)


class _Status(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class SignalPublic(_Status):
    """One input signal: its latest value (None for the forecast, or before the first), the
    latest reading's age and the age beyond which it is stale, s; fresh: age <= max_age_s;
    the median time between its recent readings, s, and whether max_age_s follows it."""

    value: float | None
    age_s: float | None = Field(description="age of the latest reading, simulated seconds")
    max_age_s: float
    fresh: bool
    interval_s: float | None = Field(None, description="median time between recent readings, "
                                     "simulated seconds (None: fewer than two)")
    learned: bool = Field(False, description="max_age_s is twice the learned interval, not a "
                          "setting")


class OverridePublic(_Status):
    """The override in force: since when, until when (None: until ended), why and who set it."""

    room: str
    since: datetime
    until: datetime | None
    reason: str
    actor: str = Field(description="the client address that set it")

    @classmethod
    def of(cls, override: Override) -> OverridePublic:
        return cls(room=override.room, since=sim_datetime(override.since_s),
                   until=sim_datetime(override.until_s), reason=override.reason,
                   actor=override.actor)


class CommandPublic(_Status):
    """The last valve command published: when, duty in [0, 1], mode (``mpc`` or
    ``thermostat``), pulse-width period s, sequence number, end of validity, and whether the
    MQTT client queued it."""

    ts: datetime
    duty: float
    mode: str
    period_s: int
    seq: int
    valid_until: datetime
    queued: bool


class EnergyToday(_Status):
    """Panel energy since local midnight, from the 20-minute rows up to the last cycle."""

    since: datetime = Field(description="local midnight in the site's time zone")
    until: datetime | None = Field(description="the last 20-minute row counted")
    cooling_kwh: float = Field(description="thermal energy removed, kWh (>= 0)")
    heating_kwh: float = Field(description="thermal energy supplied, kWh (>= 0)")
    periods: int = Field(description="20-minute rows with a heat_energy reading")


class LifecyclePublic(_Status):
    """A commissioned room's lifecycle (``service.lifecycle``): the phase, since when and why,
    the live and the candidate versions, when the next training job is due, the
    excitation's seed (None: off), and the pulse period of the valve's commands with why."""

    phase: str
    since: datetime
    reason: str
    live: str | None
    candidate: str | None
    previous: str | None
    training_due: datetime | None
    shadow_cycles: int
    excitation_seed: int | None
    pulse_period_s: int = Field(description="pulse period of the MPC's and the excitation's "
                                "valve commands now, s")
    pulse: str = Field(description="how the pulse period was chosen, or the measurement's "
                       "progress")


class PulseSwingPublic(_Status):
    """How much the valve's pulses swing a room of hand-placed models (service.pulse_watch):
    its pulse period, s, the swing measured, K (null until enough samples), the samples it
    rests on, the tolerance, K, whether the swing is within it, and the sentence to read."""

    period_s: int
    swing_k: float | None
    pulsing_samples: int
    steady_samples: int
    tolerance_k: float
    within: bool | None
    text: str

    @classmethod
    def of(cls, report: SwingReport) -> PulseSwingPublic:
        return cls(period_s=report.period_s,
                   swing_k=None if math.isnan(report.swing_k) else round(report.swing_k, 3),
                   pulsing_samples=report.pulsing_samples,
                   steady_samples=report.steady_samples, tolerance_k=report.tolerance_k,
                   within=report.within, text=report.text())


class RoomStatus(_Status):
    """One room now: who is in charge (``mode``, ``kind``) and why (``reason``), the supply,
    the override, every input signal by name (and ``forecast``), the latest plan
    (:class:`models.control.decision.Plan`), the last command, the last and the next cycle,
    the energy of today, the last store failure (None since a cycle was recorded), and its
    MQTT topics (``base``, ``valve_command``, ``status``, ``availability``)."""

    room: str
    mode: str
    kind: str | None = Field(description="what decided the latest cycle or handed over since "
                             "(models.control.decision.DecisionKind); null before the first")
    reason: str
    degraded: str | None
    supply_mode: str
    model_loaded: bool
    override: OverridePublic | None
    signals: dict[str, SignalPublic]
    plan: Plan | None
    last_command: CommandPublic | None
    last_cycle: datetime | None
    next_cycle: datetime | None
    energy_today: EnergyToday
    store_error: str | None
    topics: dict[str, str]
    lifecycle: LifecyclePublic | None = Field(
        None, description="null for a room that runs hand-placed models, or plain thermostat")
    pulse_swing: PulseSwingPublic | None = Field(
        None, description="how much the pulses swing a room of hand-placed models; null for a "
        "commissioned room (its lifecycle's pulse) or one without models")


class Ready(_Status):
    """What ``/ready`` answers (:meth:`service.runtime.Runtime.ready`): the broker connected,
    every configured model loaded, the store writable now and every room's last cycle recorded
    (``ready``: all four)."""

    ready: bool
    broker_connected: bool
    models_loaded: bool
    store_writable: bool = Field(description="a write transaction succeeds now")
    store_recording: bool = Field(description="every room's last cycle was recorded")
    store_pending_cycles: int = Field(description="cycles kept in memory, not yet recorded")
    store_rejected_cycles: int = Field(
        description="cycles the store refused as unrecordable and dropped, since start")
