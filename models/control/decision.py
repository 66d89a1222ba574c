"""The decision of one control cycle: snapshot in, decision out. No I/O, no clock, no globals.

The same function decides live (``icnn-mpc serve``), in the backtest and in unit tests; the
service builds the :class:`Snapshot` from what it received and measured, and publishes and
records the :class:`Decision`. The first check that applies decides:

1. an operator override: the thermostat;
2. supply ``off``: the valve stays closed (duty 0, mode ``mpc``);
3. no model loaded: the thermostat;
4. a required signal missing, stale or out of range: the thermostat;
5. the comfort watchdog (:mod:`models.control.watchdog`) trips or holds the room: the thermostat;
6. grid history shorter than the features need: the thermostat (``warming up: ...``);
7. a forecast that does not cover the horizon: the MPC on a persistence forecast
   (``degraded: persistence forecast``);
8. no usable plan from the solver: the thermostat (``solver: ...``).

Otherwise the plan's first move becomes the duty (:func:`models.room.valve.duty_from_heat`),
under the safety floor where it is on (:func:`safety_floor`, kind ``floor`` where it changed the
duty; for the shortfall memory after the panels fell short, :mod:`models.control.shortfall`,
at least the thermostat's duty). What decided is the decision's :class:`DecisionKind`; its
reason is prose for a person, and nothing reads state out of it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from models.control.comfort import ComfortBand
from models.control.mpc import MPCProblem, MPCSettings, MPCSolution, SolveStatus
from models.control.offset import OffsetCorrection, OneStepPrediction, shift_band
from models.control.shortfall import DEFAULT_MEMORY_S, latest_shortfall
from models.control.solvers import DEFAULT_SOLVER, solve
from models.control.watchdog import ComfortWatchdog, MpcCycle
from models.errors import DataError
from models.gaps import fill_short_gaps
from models.icnn.rollout import Horizon, RolloutWindow
from models.room.thermostat import Thermostat
from models.room.valve import duty_from_heat
from models.timebase import BASE_PERIOD_S
from models.weather.forecast import WeatherForecast, persistence_forecast
from models.weather.series import WeatherSeries

Array = NDArray[np.float64]
SupplyState = Literal["cooling", "heating", "off"]
DecisionMode = Literal["mpc", "thermostat"]

#: gaps in the grid history up to this many base periods are interpolated (1 hour)
MAX_FILLED_GAP_PERIODS = 3
#: a plan whose predicted temperatures leave this range is refused as unusable, C
PLAUSIBLE_TEMPERATURE_C = (-20.0, 60.0)
SolveFunction = Callable[[MPCProblem, str], MPCSolution]


@dataclass(frozen=True, eq=False)
class GridHistory:
    """Measured values on the 20-minute grid, oldest first, the last at ``end_s``; NaN = missing.

    end_s : UTC epoch seconds of the last grid instant (the cycle's t0), a multiple of 1200
    room_temperature_c, neighbor_temperature_c, ambient_temperature_c : shape (n,), C, at the
        grid instants ``end_s - (n - 1 - i) * 1200``
    solar_irradiance_w_m2 : shape (n,), W/m2, mean over the 20 minutes ending at instant i
    """

    end_s: int
    room_temperature_c: Array
    neighbor_temperature_c: Array
    ambient_temperature_c: Array
    solar_irradiance_w_m2: Array

    def __post_init__(self) -> None:
        if self.end_s % BASE_PERIOD_S:
            raise DataError(f"grid history: end_s {self.end_s} is not on the 20-minute grid")
        n = self.room_temperature_c.shape
        for name in ("neighbor_temperature_c", "ambient_temperature_c", "solar_irradiance_w_m2"):
            if getattr(self, name).shape != n or len(n) != 1:
                raise DataError(f"grid history: {name} has shape {getattr(self, name).shape}, "
                                f"expected {n}")

    def __len__(self) -> int:
        return int(self.room_temperature_c.shape[0])

    @property
    def time_s(self) -> NDArray[np.int64]:
        n = len(self)
        return self.end_s - BASE_PERIOD_S * np.arange(n - 1, -1, -1, dtype=np.int64)

    def room_temperature_by_instant(self) -> dict[int, float]:
        """The measured room temperature by grid instant (UTC epoch s), C; NaN where missing."""
        return dict(zip(self.time_s.tolist(), self.room_temperature_c.tolist(), strict=True))


@dataclass(frozen=True, eq=False)
class Snapshot:
    """Everything one cycle decides on, as the service measured it.

    time_s : the cycle's instant t0 (UTC epoch seconds, on the 20-minute grid)
    history : the grid history ending at t0
    room_temperature_c : the latest room temperature reading (NaN if none), C
    forecast : the latest weather forecast, or None
    supply_mode : "cooling", "heating" or "off"
    signal_problems : one text per required signal missing, stale or out of range (the service
        measures the ages), e.g. ``"room_temperature 5.0 min old (max 2.0 min)"``
    override_reason : the reason of the operator's override in force, or None
    mpc_cycles : the MPC's cycles of the last day (what the comfort watchdog judges)
    watchdog_holding : the watchdog decided the latest cycle that either it or the MPC decided
    one_step_predictions : the first-step predictions of the recent plans whose first move was
        applied (what the offset correction measures the model's errors by)
    applied_duties : (grid instant, duty in [0, 1]) of the cycles of the shortfall memory (at
        least a day) as they went out, whoever decided them (what the safety floor finds the
        panels' shortfall in)
    """

    time_s: int
    history: GridHistory
    room_temperature_c: float
    forecast: WeatherForecast | None
    supply_mode: SupplyState
    signal_problems: tuple[str, ...] = ()
    override_reason: str | None = None
    mpc_cycles: tuple[MpcCycle, ...] = ()
    watchdog_holding: bool = False
    one_step_predictions: tuple[OneStepPrediction, ...] = ()
    applied_duties: tuple[tuple[int, float], ...] = ()


@dataclass(frozen=True)
class RoomModel:
    """The learned part of a room's controller: the horizon of networks and the solver."""

    horizon: Horizon
    solver: str = DEFAULT_SOLVER


@dataclass(frozen=True)
class DecisionSettings:
    """Comfort band and MPC weights and limits of a room (cooling/heating is set per cycle).

    comfort : the band the MPC plans against
    watchdog : the comfort watchdog on the occupants' band, or None (off)
    floor_band : the occupants' band of the safety floor (:func:`safety_floor`), or None (off)
    offset : offset-free planning (:mod:`models.control.offset`), or None (off)
    shortfall_memory_s : how long after the panels fell short the floor keeps at least the
        thermostat's duty, s (:mod:`models.control.shortfall`; 0: not at all)
    """

    comfort: ComfortBand = field(default_factory=ComfortBand)
    mpc: MPCSettings = field(default_factory=MPCSettings)
    watchdog: ComfortWatchdog | None = None
    floor_band: ComfortBand | None = None
    offset: OffsetCorrection | None = None
    shortfall_memory_s: int = DEFAULT_MEMORY_S


@dataclass(frozen=True)
class Plan:
    """The last solve, for display: inputs, predicted trajectory and how it was found.

    step_end_s : shape (S,), end of every step, UTC epoch seconds
    u_kwh : shape (S,), heat per 20-minute period in every step, kWh (negative: cooling)
    room_temperature_c : shape (S,), predicted at the end of every step, C, with the offset
    lower_c, upper_c : shape (S,), the comfort band there, C
    offset_k : shape (S,) or (), the offset the plan added to the model's prediction, K
    """

    start_s: int
    step_end_s: tuple[int, ...]
    u_kwh: tuple[float, ...]
    room_temperature_c: tuple[float, ...]
    lower_c: tuple[float, ...]
    upper_c: tuple[float, ...]
    solver: str
    status: str
    cost: float
    solve_time_s: float
    message: str = ""
    supply_mode: str = ""  # "cooling" or "heating": what the duty of u_kwh[0] acts in
    offset_k: tuple[float, ...] = ()


def one_step_prediction(plan: Plan) -> OneStepPrediction | None:
    """The model's own prediction (offset removed) for the end of the plan's first step."""
    if not plan.step_end_s or not plan.room_temperature_c:
        return None
    offset = plan.offset_k[0] if plan.offset_k else 0.0
    return OneStepPrediction(plan.step_end_s[0], plan.room_temperature_c[0] - offset)


class DecisionKind(StrEnum):
    """What decided a cycle. The value is the label of the fallback metric and what the store
    keeps; :attr:`mode` is the command's mode (``mpc`` where the controller's plan or its
    "nothing to do" decided, else ``thermostat``)."""

    MPC = "mpc"
    #: the MPC's duty, raised to the thermostat's or closed by the safety floor
    FLOOR = "floor"
    SUPPLY_OFF = "supply_off"
    OVERRIDE = "override"
    NO_MODEL = "no_model"
    #: a commissioning room without a live model: the thermostat keeps the band, the valve
    #: follows the excitation inside it (service.lifecycle)
    COMMISSIONING = "commissioning"
    #: the same while a candidate plans without acting (its plan is the cycle's)
    SHADOW = "shadow"
    SIGNALS = "signals"
    COMFORT_WATCHDOG = "comfort_watchdog"
    WARMING_UP = "warming_up"
    PROBLEM = "problem"
    SOLVER = "solver"
    #: the service's own: the decision step overran its limit, earlier solves still hang, or
    #: it raised
    TIMEOUT = "timeout"
    BUSY = "busy"
    ERROR = "error"

    @property
    def mode(self) -> DecisionMode:
        return "mpc" if self in (DecisionKind.MPC, DecisionKind.FLOOR,
                                 DecisionKind.SUPPLY_OFF) else "thermostat"

    @property
    def is_fallback(self) -> bool:
        """The thermostat decided in place of the MPC."""
        return self.mode == "thermostat"


#: the kinds that are fallbacks, in declaration order (the metric's label values)
FALLBACK_KINDS: tuple[DecisionKind, ...] = tuple(k for k in DecisionKind if k.is_fallback)


@dataclass(frozen=True)
class Decision:
    """What the cycle decided: the duty cycle for the coming period, what decided (``kind``)
    and why, in words (``reason``)."""

    kind: DecisionKind
    duty: float
    reason: str
    plan: Plan | None = None
    degraded: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", DecisionKind(self.kind))  # ValueError: not a kind
        if not (math.isfinite(self.duty) and 0.0 <= self.duty <= 1.0):
            raise ValueError(f"decision: duty must be finite in [0, 1], got {self.duty!r}")

    @property
    def mode(self) -> DecisionMode:
        return self.kind.mode


def decide(
    snapshot: Snapshot,
    model: RoomModel | None,
    settings: DecisionSettings,
    thermostat: Thermostat,
    solve_function: SolveFunction = solve,
) -> Decision:
    """The decision of one cycle (see the module docstring for the order of the checks).

    ``thermostat`` is stepped (it keeps its hysteresis state) whenever it decides.
    """
    if snapshot.override_reason is not None:
        return _thermostat(snapshot, thermostat, DecisionKind.OVERRIDE,
                           f"override: {snapshot.override_reason}")
    if snapshot.supply_mode == "off":
        return Decision(DecisionKind.SUPPLY_OFF, 0.0, "supply off: valve closed")
    if model is None:
        return _thermostat(snapshot, thermostat, DecisionKind.NO_MODEL, "no model loaded")
    if snapshot.signal_problems:
        return _thermostat(snapshot, thermostat, DecisionKind.SIGNALS,
                           "signals: " + "; ".join(snapshot.signal_problems))
    if settings.watchdog is not None:
        verdict = settings.watchdog.verdict(snapshot.time_s, snapshot.mpc_cycles,
                                            snapshot.history.room_temperature_by_instant(),
                                            snapshot.watchdog_holding)
        if verdict is not None:
            return _thermostat(snapshot, thermostat, DecisionKind.COMFORT_WATCHDOG, verdict)
    horizon = model.horizon
    need = horizon.history_periods
    history, covered = _filled_history(snapshot.history, need)
    if history is None:
        return _thermostat(snapshot, thermostat, DecisionKind.WARMING_UP,
                           f"warming up: {covered * BASE_PERIOD_S / 3600:.1f} h of "
                           f"{need * BASE_PERIOD_S / 3600:.1f} h history")
    degraded = None
    forecast = snapshot.forecast
    if forecast is None or not covers(forecast, snapshot.time_s, horizon):
        forecast = _persistence(snapshot.history, snapshot.time_s, horizon)
        degraded = "persistence forecast"
    window = rollout_window(history, forecast, snapshot.time_s, horizon)
    mpc_settings = _with_mode(settings.mpc, "cooling" if snapshot.supply_mode == "cooling"
                              else "heating")
    offset_note = ""
    offset: Array | None = None
    try:
        problem = MPCProblem.build(horizon, window, settings.comfort, mpc_settings)
        if settings.offset is not None:
            disturbance, samples = settings.offset.disturbance_k(
                snapshot.time_s, snapshot.one_step_predictions,
                snapshot.history.room_temperature_by_instant())
            offset = settings.offset.per_step_k(disturbance, horizon.end_offsets_s)
            lower, upper = shift_band(problem.lower_c, problem.upper_c, offset)
            problem = MPCProblem(horizon, window, lower, upper, mpc_settings)
            offset_note = f", offset {disturbance:+.2f} K of {samples} errors"
    except ValueError as exc:
        return _thermostat(snapshot, thermostat, DecisionKind.PROBLEM, f"problem: {exc}")
    solution = solve_function(problem, model.solver)
    usable = _usable(solution)
    if usable is not None:
        return _thermostat(snapshot, thermostat, DecisionKind.SOLVER, f"solver: {usable}",
                           _plan(problem, solution, offset))
    duty = duty_from_heat(float(solution.u_kwh[0]), mpc_settings.mode, mpc_settings.max_heat_kwh)
    reason = f"mpc: {solution.status.value}{offset_note}"
    kind = DecisionKind.MPC
    if settings.floor_band is not None:
        floored, why = safety_floor(duty, snapshot, settings.floor_band, thermostat,
                                    settings.shortfall_memory_s)
        if why is not None:
            kind, duty, reason = DecisionKind.FLOOR, floored, f"floor: {why} ({reason})"
    return Decision(kind, duty, reason, _plan(problem, solution, offset), degraded)


def band_excursion(room_c: float, time_s: int, supply: SupplyState,
                   band: ComfortBand) -> tuple[str | None, str | None]:
    """Where ``room_c`` (C) lies outside ``band`` at ``time_s``: (the edge it passed on the
    side the supply acts on, e.g. ``"above 25.0 C"`` in cooling; the edge on the other side),
    each None where it did not. Both None with the supply off or without a finite reading."""
    if supply == "off" or not math.isfinite(room_c):
        return None, None
    lower, upper = band.bounds(np.array([time_s]))
    lo, hi = float(lower[0]), float(upper[0])
    above = f"above {hi:.1f} C" if room_c > hi else None
    below = f"below {lo:.1f} C" if room_c < lo else None
    return (above, below) if supply == "cooling" else (below, above)


def safety_floor(duty: float, snapshot: Snapshot, band: ComfortBand,
                 thermostat: Thermostat | None = None,
                 shortfall_memory_s: int = 0) -> tuple[float, str | None]:
    """The MPC's ``duty`` (in [0, 1]) under the safety floor; returns (duty, why it changed or
    None where it stands).

    With the measured room temperature outside ``band`` on the side the supply acts on
    (:func:`band_excursion`), the duty is what the thermostat commands there: open, 1.0 (its
    opening threshold lies inside the band). Outside on the other side the valve closes. The
    floor holds for this cycle only: back inside the band, the MPC's duty stands, except that
    for ``shortfall_memory_s`` after the panels fell short (:mod:`models.control.shortfall`,
    found in ``snapshot.applied_duties``) the duty is at least what ``thermostat`` commands
    (stepped here: it keeps its hysteresis). Without a finite reading, or with the supply off,
    the duty stands.
    """
    t_c, supply = snapshot.room_temperature_c, snapshot.supply_mode
    acting_edge, other_edge = band_excursion(t_c, snapshot.time_s, supply, band)
    if acting_edge is not None and duty < 1.0:
        return 1.0, f"{t_c:.2f} C {acting_edge}, the thermostat's duty 1.00"
    if other_edge is not None and duty > 0.0:
        return 0.0, f"{t_c:.2f} C {other_edge} in {supply}: valve closed"
    if (thermostat is None or shortfall_memory_s <= 0 or supply == "off"
            or acting_edge is not None or other_edge is not None or not math.isfinite(t_c)):
        return duty, None
    short = latest_shortfall(snapshot.time_s, dict(snapshot.applied_duties),
                             snapshot.history.room_temperature_by_instant(), band, supply,
                             shortfall_memory_s)
    if short is None:
        return duty, None
    wanted = thermostat.step(t_c, snapshot.time_s, supply_mode=supply)
    if duty >= wanted:
        return duty, None
    hours = (snapshot.time_s - short.time_s) / 3600.0
    return wanted, (f"{short.describe()} {hours:.1f} h ago, the thermostat's duty "
                    f"{wanted:.2f}")


def _thermostat(snapshot: Snapshot, thermostat: Thermostat, kind: DecisionKind, reason: str,
                plan: Plan | None = None) -> Decision:
    mode = snapshot.supply_mode
    if mode == "off":
        return Decision(kind, 0.0, reason + "; supply off", plan)
    duty = thermostat.step(snapshot.room_temperature_c, snapshot.time_s, supply_mode=mode)
    return Decision(kind, duty, reason, plan)


def _with_mode(settings: MPCSettings, mode: Literal["cooling", "heating"]) -> MPCSettings:
    return settings if settings.mode == mode else replace(settings, mode=mode)


def _usable(solution: MPCSolution) -> str | None:
    """None if the plan may be executed, else why not."""
    if not solution.has_plan:
        return f"{solution.status.value}, no plan ({solution.message or 'no message'})"
    if solution.status not in (SolveStatus.OPTIMAL, SolveStatus.FEASIBLE, SolveStatus.TIME_LIMIT):
        return f"{solution.status.value} ({solution.message or 'no message'})"
    lo, hi = PLAUSIBLE_TEMPERATURE_C
    t = solution.room_temperature_c
    if not (np.all(np.isfinite(t)) and np.all((t >= lo) & (t <= hi))):
        return f"implausible prediction {np.round(t, 1).tolist()} C"
    return None


def _plan(problem: MPCProblem, solution: MPCSolution, offset_k: Array | None = None
          ) -> Plan | None:
    """The plan of a solve; with ``offset_k`` (S,) the prediction is the corrected one and the
    band the one planned against (the problem's bounds are that band moved by the offset)."""
    if not solution.has_plan:
        return None
    start = int(problem.window.start_s[0])
    temperature_c, lower_c, upper_c = (
        solution.room_temperature_c, problem.lower_c, problem.upper_c)
    if offset_k is not None:
        temperature_c, lower_c, upper_c = (
            temperature_c + offset_k, lower_c + offset_k, upper_c + offset_k)
    return Plan(
        start_s=start,
        step_end_s=tuple(int(start + o) for o in problem.horizon.end_offsets_s),
        u_kwh=tuple(float(u) for u in solution.u_kwh),
        room_temperature_c=tuple(float(t) for t in temperature_c),
        lower_c=tuple(float(x) for x in lower_c),
        upper_c=tuple(float(x) for x in upper_c),
        solver=solution.solver,
        status=solution.status.value,
        cost=float(solution.cost),
        solve_time_s=float(solution.solve_time_s),
        message=solution.message,
        supply_mode=problem.settings.mode,
        offset_k=() if offset_k is None else tuple(float(x) for x in offset_k),
    )


# --------------------------------------------------------------------------------------------
# from measurements to the rollout window


def _filled_history(history: GridHistory, need: int) -> tuple[GridHistory | None, int]:
    """The history with gaps of up to an hour interpolated, if its last ``need + 1`` instants are
    all known; else (None, periods covered by the contiguous known suffix)."""
    arrays = [history.room_temperature_c, history.neighbor_temperature_c,
              history.ambient_temperature_c, history.solar_irradiance_w_m2]
    filled = [_fill_gaps(a) for a in arrays]
    # the neighbour temperature is used at t0 only
    known = np.isfinite(filled[0]) & np.isfinite(filled[2]) & np.isfinite(filled[3])
    known[-1] &= bool(np.isfinite(filled[1][-1]))
    suffix = 0
    for ok in known[::-1]:
        if not ok:
            break
        suffix += 1
    covered = max(0, suffix - 1)
    if suffix < need + 1:
        return None, covered
    return GridHistory(history.end_s, *filled), covered


def _fill_gaps(values: Array) -> Array:
    """``values`` with interior gaps of up to MAX_FILLED_GAP_PERIODS interpolated; gaps at the
    ends stay missing (nothing measured lies beyond them)."""
    return fill_short_gaps(values, MAX_FILLED_GAP_PERIODS, edges="leave")[0]


def covers(forecast: WeatherForecast, t0_s: int, horizon: Horizon) -> bool:
    """Whether ``forecast`` covers t0 + 20 min .. the end of the horizon."""
    end = t0_s + horizon.forecast_periods * BASE_PERIOD_S
    t = forecast.time_s
    finite = (np.isfinite(forecast.ambient_temperature_c)
              & np.isfinite(forecast.solar_irradiance_w_m2))
    return bool(t.size and t[0] <= t0_s + BASE_PERIOD_S and t[-1] >= end and finite.all())


def _persistence(history: GridHistory, t0_s: int, horizon: Horizon) -> WeatherForecast:
    """Persistence forecast from the measured history (:func:`persistence_forecast` when a day of
    irradiance is known; otherwise temperature and irradiance are both held)."""
    horizon_s = horizon.forecast_periods * BASE_PERIOD_S
    amb = _fill_gaps(history.ambient_temperature_c)
    sun = _fill_gaps(history.solar_irradiance_w_m2)
    day = 86400 // BASE_PERIOD_S + 1
    if len(history) > day and np.all(np.isfinite(amb[-day:])) and np.all(np.isfinite(sun[-day:])):
        # the weather grid stamps interval starts: the interval ending at instant i starts 20 min
        # earlier; its temperature is the reading at its end, as the measurement table has it
        series = WeatherSeries(history.time_s[-day:] - BASE_PERIOD_S, amb[-day:], sun[-day:],
                               BASE_PERIOD_S)
        return persistence_forecast(series, t0_s, horizon_s, BASE_PERIOD_S)
    n = horizon.forecast_periods
    times = t0_s + BASE_PERIOD_S * np.arange(1, n + 1, dtype=np.int64)
    last_amb = float(amb[np.isfinite(amb)][-1]) if np.isfinite(amb).any() else 20.0
    last_sun = float(sun[np.isfinite(sun)][-1]) if np.isfinite(sun).any() else 0.0
    return WeatherForecast(times, np.full(n, last_amb), np.full(n, last_sun), BASE_PERIOD_S)


def rollout_window(history: GridHistory, forecast: WeatherForecast, t0_s: int,
                   horizon: Horizon) -> RolloutWindow:
    """The rollout window of one problem from the grid history and a forecast covering it.

    Ambient forecast values are interpolated linearly to the grid instants; irradiance means are
    taken at the interval ends (exact for a 20-minute forecast aligned to the grid, as
    ``sim-room`` and the contract's example publish it).
    """
    h, f = horizon.history_periods, horizon.forecast_periods
    if len(history) < h + 1 or history.end_s != t0_s:
        raise DataError(f"rollout window: need {h + 1} history values ending at t0")
    instants = t0_s + BASE_PERIOD_S * np.arange(1, f + 1, dtype=np.float64)
    amb_f = np.interp(instants, forecast.time_s, forecast.ambient_temperature_c)
    sun_f = np.interp(instants, forecast.time_s, forecast.solar_irradiance_w_m2)
    return RolloutWindow(
        start_s=np.array([t0_s], dtype=np.int64),
        room_history_c=history.room_temperature_c[None, -(h + 1):],
        neighbor_c=history.neighbor_temperature_c[-1:],
        ambient_c=np.concatenate([history.ambient_temperature_c[-(h + 1):], amb_f])[None, :],
        solar_w_m2=np.concatenate([history.solar_irradiance_w_m2[len(history) - h:], sun_f])[
            None, :
        ],
    )
