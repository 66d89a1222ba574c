"""The backtest loop: a controller against the simulated room, minute by minute, in one process.

The learned MPC and the thermostat run inside ``serve``'s :class:`service.controller.RoomController`
with a real SQLite store; only the clock (the loop's simulated minute) and the transport are
swapped: readings go as the contract's payloads through :func:`service.ingest.ingest`, commands to
a :class:`~service.backtest.gateway.MemoryGateway`. The oracle (:mod:`models.control.oracle`)
reads the room's true state and weather, so it is a controller of its own; its commands take the
same path through the gateway. The room first runs ``warmup_days`` under the gateway's thermostat
while the controller listens and records its grid rows, and the controller restores its history
from the store (:meth:`RoomController.restore`), so the MPC decides from the first cycle.

Order within every simulated minute t (UTC s): (1) at a grid instant, the forecast and the
supply mode reach the inputs, then the cycle of t runs; (2) the controller's minute job; (3) the
gateway sets the valve's open share from the command in force, or its own thermostat; (4) the
room steps the minute; (5) its sensors, stamped t + 60 s, reach the inputs.
``docs/backtest-and-experiment.md`` describes the run and its outputs.
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from models.control.decision import Decision, DecisionKind, RoomModel
from models.control.oracle import PAPER_STEP_PERIODS, Exogenous, OracleProblem, solve_oracle
from models.errors import ConfigError
from models.room.disturbances import DisturbanceProcess, Disturbances, SensorFaults
from models.room.plant import STEP_S, Room, RoomParameters, RoomState
from models.room.thermostat import FixedSetpointThermostat, Thermostat
from models.signals import SENSOR_NAMES
from models.timebase import BASE_PERIOD_S, format_utc
from models.weather.forecast import (
    ForecastError,
    WeatherForecast,
    perfect_forecast,
    persistence_forecast,
)
from service.backtest.gateway import GatewayCounters, MemoryGateway
from service.commissioning import RoomCommissioning
from service.config import RoomSettings, TrainingSettings
from service.controller import HISTORY_PERIODS, RoomController
from service.ingest import NotOurs, Rejected, ingest
from service.metrics import Metrics
from service.registry import Registry
from service.simroom.device import WeatherSource
from service.store import Store
from service.topics import (
    SENSOR_RANGES,
    forecast_payload,
    sensor_payload,
    supply_mode_payload,
    valve_command_payload,
)
from service.trainer import TrainingJobs

ControllerKind = Literal["mpc", "thermostat", "thermostat-fixed", "oracle", "commissioned"]
ForecastKind = Literal["perfect", "noisy", "persistence"]
CONTROLLERS: tuple[ControllerKind, ...] = ("mpc", "thermostat", "thermostat-fixed", "oracle",
                                           "commissioned")
FORECASTS: tuple[ForecastKind, ...] = ("perfect", "noisy", "persistence")

#: the "noisy" forecast: errors of the order of a day-ahead weather forecast (temperature error
#: growing to 1.5 K at long leads, irradiance off by 40 % (relative standard deviation))
NOISY_FORECAST = ForecastError(temperature_std_k=1.5, irradiance_rel_std=0.4)
#: ``--events``: what the paper's experiments met (blinds opened by wind, lost connection to the
#: actuators, sensor noise and dropouts), at the rates of :class:`Disturbances`
EVENTS = Disturbances(blinds=True, connection_loss=True, noise=True, dropouts=True)
FORECAST_HORIZON_S = 25 * 3600
#: the oracle's pulse-width period, s: one minute delivers its plan, an average power over each
#: 20-minute period; the MPC's 1200 s pulse would miss the period's end (docs, "The oracle")
ORACLE_PWM_PERIOD_S = 60
#: decimals of the sensor payloads, as the simulated room publishes them
SENSOR_DECIMALS = {"room_temperature": 4, "neighbor_temperature": 4, "ambient_temperature": 3,
                   "solar_irradiance": 2, "heat_energy": 7}
ProgressFunction = Callable[[int, int, "BacktestRun"], None]


@dataclass(frozen=True)
class BacktestSpec:
    """What one backtest runs.

    controller : "mpc" (needs a model), "thermostat" (``serve``'s controller without a model,
        not commissioning),
        "thermostat-fixed" (no controller: the gateway's own thermostat on one setpoint all day,
        :class:`models.room.thermostat.FixedSetpointThermostat`) or "oracle"
    start_s : first simulated instant, UTC epoch seconds, on the 20-minute grid
    days : simulated days after the warm-up
    room : the controller's settings of the room (band, weights, capacity, solver, ages)
    params : the simulated room
    forecast : "perfect", "noisy" (:data:`NOISY_FORECAST`) or "persistence" (temperature held,
        irradiance of the day before); "commissioned": ``serve``'s controller of a room
        without a model that commissions itself (``service.lifecycle``), its training jobs run
        while the simulated clock stands still
    events : switch on ``event_rates`` (which events, how often; :data:`EVENTS`) from the start
    oracle_pwm_period_s : the pulse-width period of the oracle's commands, s (a divisor of 1200)
    seed : seeds the events, the sensor faults and the forecast error
    """

    controller: ControllerKind
    start_s: int
    days: float
    room: RoomSettings = field(default_factory=lambda: RoomSettings(name="room"))
    params: RoomParameters = field(default_factory=RoomParameters)
    forecast: ForecastKind = "perfect"
    events: bool = False
    seed: int = 0
    warmup_days: float = 2.0
    timezone: str = "Europe/Zurich"
    site: str = "backtest"
    event_rates: Disturbances = EVENTS
    oracle_pwm_period_s: int = ORACLE_PWM_PERIOD_S
    #: "commissioned": where the model versions go (None: beside the store)
    registry: Path | None = None
    training: TrainingSettings = field(default_factory=TrainingSettings)

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ConfigError(f"backtest: controller must be one of {CONTROLLERS}, got "
                              f"{self.controller!r}")
        if self.forecast not in FORECASTS:
            raise ConfigError(f"backtest: forecast must be one of {FORECASTS}, got "
                              f"{self.forecast!r}")
        if self.start_s % BASE_PERIOD_S:
            raise ConfigError(f"backtest: start {format_utc(self.start_s)} is not on the "
                              "20-minute grid")
        if not (math.isfinite(self.days) and 0.0 < self.days <= 366.0) or \
                round(self.days * 86400) % BASE_PERIOD_S:
            raise ConfigError(f"backtest: days must be a whole number of 20-minute periods in "
                              f"(0, 366], got {self.days!r}")
        if not (60 <= self.oracle_pwm_period_s <= BASE_PERIOD_S
                and BASE_PERIOD_S % self.oracle_pwm_period_s == 0
                and self.oracle_pwm_period_s % 60 == 0):
            raise ConfigError(f"backtest: the oracle's pulse-width period must be whole minutes "
                              f"dividing 1200 s, got {self.oracle_pwm_period_s}")
        if not 0.0 <= self.warmup_days <= 30.0:
            raise ConfigError(f"backtest: warmup_days must be in [0, 30], got "
                              f"{self.warmup_days!r}")

    @property
    def end_s(self) -> int:
        return self.start_s + round(self.days * 86400)

    @property
    def minutes(self) -> int:
        return (self.end_s - self.start_s) // STEP_S

    def describe(self) -> dict[str, Any]:
        """The spec as JSON-serialisable data (for kpi.json)."""
        return {
            "controller": self.controller, "start": format_utc(self.start_s),
            "end": format_utc(self.end_s), "days": self.days, "forecast": self.forecast,
            "events": list(self.event_rates.enabled) if self.events else [],
            "event_rates": {"blinds_per_day": self.event_rates.blinds_per_day,
                            "connection_loss_per_day": self.event_rates.connection_loss_per_day,
                            "dropout_probability": self.event_rates.dropout_probability,
                            "noise_temperature_k": self.event_rates.noise_temperature_k}
            if self.events else None,
            "seed": self.seed,
            "warmup_days": self.warmup_days, "timezone": self.timezone,
            "max_heat_kwh": self.room.max_heat_kwh, "solver": self.room.solver,
            "oracle_pwm_period_s": self.oracle_pwm_period_s if self.controller == "oracle"
            else None,
            "weights": {"input": self.room.input_weight, "slack": self.room.slack_weight,
                        "slack_linear": self.room.slack_linear_weight},
        }


@dataclass(frozen=True)
class CycleRecord:
    """One control cycle: who decided what, how long it took, and the room's true state then.

    kind : what decided (a :class:`models.control.decision.DecisionKind` value)
    solve_ms : wall time of the decision with a solve (build and solve), as ``serve`` measures it
    solver_ms : the solver's own time; u_kwh : the plan (heat per period per step), if any
    """

    time_s: int
    kind: str
    reason: str
    duty: float
    solve_ms: float | None
    solver_ms: float | None
    status: str | None
    degraded: str | None
    supply: str
    air_c: float
    mass_c: float
    neighbor_c: float
    u_kwh: tuple[float, ...] = ()
    cost: float | None = None

    @property
    def mode(self) -> str:
        """The command's mode: ``mpc`` or ``thermostat``."""
        return DecisionKind(self.kind).mode


@dataclass(frozen=True, eq=False)
class MinuteSeries:
    """The run minute by minute, each array of shape (N,).

    time_s : end of every minute, UTC s; room_c, neighbor_c : true air temperatures then, C
    ambient_c, solar_w_m2 : the weather during the minute; heat_kwh : panel heat in the minute,
    kWh (negative when cooling); open_fraction : the valve's open share of the minute;
    commanded : a controller's command set the valve (else the gateway's thermostat);
    connection_lost, blinds_open : the events; heating : the supply was in heating mode
    """

    time_s: NDArray[np.int64]
    room_c: NDArray[np.float64]
    neighbor_c: NDArray[np.float64]
    ambient_c: NDArray[np.float64]
    solar_w_m2: NDArray[np.float64]
    heat_kwh: NDArray[np.float64]
    open_fraction: NDArray[np.float64]
    commanded: NDArray[np.bool_]
    connection_lost: NDArray[np.bool_]
    blinds_open: NDArray[np.bool_]
    heating: NDArray[np.bool_]

    COLUMNS = ("time_s", "room_c", "neighbor_c", "ambient_c", "solar_w_m2", "heat_kwh",
               "open_fraction", "commanded", "connection_lost", "blinds_open", "heating")

    def __len__(self) -> int:
        return int(self.time_s.shape[0])


@dataclass(frozen=True, eq=False)
class BacktestRun:
    """Everything a backtest measured; :mod:`service.backtest.kpi` turns it into figures."""

    spec: BacktestSpec
    minutes: MinuteSeries
    cycles: tuple[CycleRecord, ...]
    gateway: GatewayCounters
    rejected_inputs: int
    ledger_panel_kwh: float
    step_periods: tuple[int, ...]
    wall_s: float
    horizon: list[dict[str, Any]] = field(default_factory=list)


class _EventTable:
    """The events of the run, drawn once per minute from the seeded process, so that the room
    and the oracle (which looks ahead) see the same ones."""

    def __init__(self, config: Disturbances, seed: int, start_s: int, end_s: int) -> None:
        process = DisturbanceProcess(config, seed)
        self.start_s = start_s
        self.factor: list[float] = []
        self.lost: list[bool] = []
        self.blinds: list[bool] = []
        for t in range(start_s, end_s, STEP_S):  # in time order, as the process asks
            self.factor.append(process.solar_gain_factor(t))
            self.blinds.append(process.blinds_open(t))
            self.lost.append(process.connection_lost(t))

    def _index(self, time_s: int) -> int | None:
        i = (int(time_s) - self.start_s) // STEP_S
        return i if 0 <= i < len(self.factor) else None

    def solar_gain_factor(self, time_s: int) -> float:
        i = self._index(time_s)
        return 1.0 if i is None else self.factor[i]

    def connection_lost(self, time_s: int) -> bool:
        i = self._index(time_s)
        return False if i is None else self.lost[i]

    def blinds_open(self, time_s: int) -> bool:
        i = self._index(time_s)
        return False if i is None else self.blinds[i]


class _Inputs:
    """Readings to the controller as the messages of its room's topics, through the runtime's
    path (:func:`service.ingest.ingest`), counting rejections. A fault of ours on that path
    (the rejection ``internal_error``, which ``serve`` counts and survives) ends the backtest."""

    def __init__(self, controller: RoomController | None) -> None:
        self.controller = controller
        self.rejected = 0
        self._supply: str | None = None
        self._rooms = {} if controller is None else {controller.topics.base: controller}

    def _send(self, topic: str, payload: bytes, time_s: int) -> None:
        result = ingest(topic, payload, time_s, self._rooms)
        if isinstance(result, Rejected):
            if result.error is not None:
                raise result.error
            self.rejected += 1
        elif isinstance(result, NotOurs):
            raise RuntimeError(f"backtest: {topic} is not the room's topic")

    def sensors(self, time_s: int, values: dict[str, float]) -> None:
        c = self.controller
        if c is None:
            return
        for name, value in values.items():
            self._send(c.topics.sensor(name), sensor_payload(value, time_s), time_s)

    def supply(self, time_s: int, mode: str, every_period: bool) -> None:
        c = self.controller
        if c is None or not (mode != self._supply or every_period):
            return
        self._send(c.topics.supply_mode, supply_mode_payload(mode, time_s), time_s)
        self._supply = mode

    def forecast(self, time_s: int, forecast: WeatherForecast) -> None:
        c = self.controller
        if c is None:
            return
        # a weather source publishes within the contract's ranges: a noisy forecast of a clear
        # June noon can exceed the 2000 W/m2 that the payload accepts
        low, high = SENSOR_RANGES["solar_irradiance"]
        payload = forecast_payload(
            forecast.time_s.tolist(),
            [round(x, 3) for x in forecast.ambient_temperature_c.tolist()],
            [round(min(high, max(low, x)), 2) for x in forecast.solar_irradiance_w_m2.tolist()])
        self._send(c.topics.forecast_weather, payload, time_s)


class _OracleController:
    """The oracle in the loop: every cycle the QP on the room's true state and weather, its
    first move published through the gateway as a valve command (mode ``mpc``, valid for two
    control periods like the MPC's, pulse-width period ``spec.oracle_pwm_period_s``)."""

    def __init__(self, spec: BacktestSpec, weather: WeatherSource, events: _EventTable,
                 gateway: MemoryGateway, step_periods: tuple[int, ...]) -> None:
        room = spec.room
        self.spec = spec
        self.weather = weather
        self.events = events
        self.gateway = gateway
        self.step_periods = step_periods
        # the MPC's problem: the same planning margin inside the band (comfort is judged on the
        # band itself, for both)
        self.band = room.planning_band(spec.timezone)
        self.settings = room.mpc_settings()
        self.topics = room.topics(spec.site)
        self._seq = 0

    def _sample(self, time_s: int) -> tuple[float, float]:
        sample = self.weather.sample(time_s)
        return sample.ambient_temperature_c, sample.solar_irradiance_w_m2

    def run_cycle(self, t0_s: int, room: Room) -> CycleRecord:
        started = time.perf_counter()
        mode = room.supply_mode_at(t0_s)
        minutes = sum(self.step_periods) * BASE_PERIOD_S // STEP_S
        exogenous = Exogenous.from_functions(self.spec.params, t0_s, minutes, self._sample,
                                             self.events.solar_gain_factor)
        problem = OracleProblem.build(self.spec.params, room.state, mode, self.band,
                                      self.settings, exogenous, self.step_periods)
        solution = solve_oracle(problem, self.settings.time_limit_s)
        solve_ms = 1000.0 * (time.perf_counter() - started)
        ok = solution.u_kwh.size > 0
        payload = valve_command_payload(solution.duty, self.spec.oracle_pwm_period_s, "mpc",
                                        self._seq,
                                        t0_s, t0_s + 2 * BASE_PERIOD_S)
        self._seq += 1
        self.gateway.publish_command(self.topics, payload, 2 * BASE_PERIOD_S)
        state = room.state
        return CycleRecord(
            t0_s, DecisionKind.MPC.value if ok else DecisionKind.SOLVER.value,
            f"oracle: {solution.status.value}" if ok else f"solver: {solution.message}",
            solution.duty, solve_ms, 1000.0 * solution.solve_time_s, solution.status.value, None,
            mode, state.air_c, state.mass_c, state.neighbor_c,
            tuple(float(u) for u in solution.u_kwh), solution.cost if ok else None)


def _forecast(kind: ForecastKind, weather: WeatherSource, t_s: int, seed: int) -> WeatherForecast:
    n = -(-FORECAST_HORIZON_S // BASE_PERIOD_S)
    if kind == "persistence":
        history = weather.series(t_s - 2 * 86400, t_s)
        return persistence_forecast(history, t_s, FORECAST_HORIZON_S, BASE_PERIOD_S)
    series = weather.series(t_s, t_s + n * BASE_PERIOD_S)
    error = NOISY_FORECAST if kind == "noisy" else None
    return perfect_forecast(series, t_s, FORECAST_HORIZON_S, BASE_PERIOD_S, error=error,
                            seed=seed)


def _sensor_values(m_room_c: float, m_neighbor_c: float, ambient_c: float, sun_w_m2: float,
                   heat_kwh: float) -> dict[str, float]:
    return dict(zip(SENSOR_NAMES, (m_room_c, m_neighbor_c, ambient_c, sun_w_m2, heat_kwh),
                    strict=True))


def _measured(values: dict[str, float], faults: SensorFaults | None,
              time_s: int) -> dict[str, float]:
    out = {}
    for name, value in values.items():
        reading = value if faults is None else faults.measure(name, value, time_s)
        if math.isfinite(reading):  # a dropout sends nothing
            out[name] = round(reading, SENSOR_DECIMALS[name])
    return out


def run_backtest(
    spec: BacktestSpec,
    weather: WeatherSource,
    model: RoomModel | None = None,
    *,
    progress: ProgressFunction | None = None,
    store_path: Path | None = None,
) -> BacktestRun:
    """Run ``spec`` against the simulated room; see the module docstring for the order.

    ``model`` is the learned MPC's (required for ``controller="mpc"``, ignored otherwise);
    ``store_path`` keeps the controller's SQLite store there (default: a temporary file).
    """
    if spec.controller == "mpc" and model is None:
        raise ConfigError("backtest: the mpc controller needs a model (--model FILE ...)")
    with tempfile.TemporaryDirectory(prefix="icnn-mpc-backtest-") as tmp:
        path = store_path or Path(tmp) / "store.sqlite"
        if path.exists():
            path.unlink()
        store = Store(path)
        try:
            return _run(spec, weather, model if spec.controller == "mpc" else None, store,
                        progress)
        finally:
            store.close()


def _run(spec: BacktestSpec, weather: WeatherSource, model: RoomModel | None, store: Store,
         progress: ProgressFunction | None) -> BacktestRun:
    wall = time.perf_counter()
    clock = [float(spec.start_s)]
    gateway = MemoryGateway(lambda: clock[0])
    band = spec.room.comfort_band(spec.timezone)
    # the gateway's own; the fixed-setpoint baseline is that thermostat alone, no controller
    local_thermostat = (FixedSetpointThermostat(band) if spec.controller == "thermostat-fixed"
                        else Thermostat(band))
    step_periods = (tuple(int(p) for p in model.horizon.step_periods) if model is not None
                    else PAPER_STEP_PERIODS)
    horizon_s = sum(step_periods) * BASE_PERIOD_S
    events = _EventTable(spec.event_rates if spec.events else Disturbances(), spec.seed,
                         spec.start_s, spec.end_s + horizon_s)
    controller: RoomController | None = None
    oracle: _OracleController | None = None
    jobs: TrainingJobs | None = None
    if spec.controller == "oracle":
        oracle = _OracleController(spec, weather, events, gateway, step_periods)
    elif spec.controller != "thermostat-fixed":
        commissioning = None
        if spec.controller == "commissioned":
            registry = spec.registry or store.path.parent / "models"
            commissioning = RoomCommissioning(spec.room, store, Registry(registry))
            jobs = TrainingJobs(spec.training, store.path, registry)
        controller = RoomController(spec.room, spec.site, spec.timezone, model, store, gateway,
                                    Metrics(), speed=1.0, commissioning=commissioning)
    inputs = _Inputs(controller)
    room = _warm_up(spec, weather, local_thermostat, inputs, store, clock)
    if controller is not None:
        controller.restore(spec.start_s)
    room = Room(spec.params, initial=room.state, blinds=events)
    ledger_start_j = room.ledger.panel_j
    faults = SensorFaults(spec.event_rates, spec.seed, STEP_S) if spec.events else None
    n = spec.minutes
    cols: dict[str, list[Any]] = {name: [] for name in MinuteSeries.COLUMNS}
    cycles: list[CycleRecord] = []
    day_minutes = 1440
    t = spec.start_s
    for i in range(n):
        clock[0] = float(t)
        mode = room.supply_mode_at(t)
        if t % BASE_PERIOD_S == 0:
            inputs.forecast(t, _forecast(spec.forecast, weather, t, spec.seed))
            if controller is not None:
                cycles.append(_cycle(controller, t, room, mode))
            elif oracle is not None:
                cycles.append(oracle.run_cycle(t, room))
        if controller is not None:
            controller.run_minute(t, t)
            if jobs is not None and t % BASE_PERIOD_S == 0 and controller.training_due(t):
                jobs.run_blocking(controller, t)
        fallback = local_thermostat.step(room.state.air_c, t, supply_mode=mode)
        lost = events.connection_lost(t)
        commanded_fraction = None if lost else gateway.open_fraction(t, t + STEP_S)
        fraction = fallback if commanded_fraction is None else commanded_fraction
        sample = weather.sample(t)
        m = room.step(fraction, sample, t)
        t += STEP_S
        clock[0] = float(t)
        ambient_c = 0.5 * (sample.ambient_temperature_c
                           + weather.sample(t).ambient_temperature_c)
        values = _sensor_values(m.room_temperature_c, m.neighbor_temperature_c, ambient_c,
                                m.solar_irradiance_w_m2, m.heat_energy_kwh)
        inputs.sensors(t, _measured(values, faults, t))
        inputs.supply(t, room.supply_mode_at(t), every_period=t % BASE_PERIOD_S == 0)
        for key, value in (("time_s", t), ("room_c", m.room_temperature_c),
                           ("neighbor_c", m.neighbor_temperature_c),
                           ("ambient_c", sample.ambient_temperature_c),
                           ("solar_w_m2", sample.solar_irradiance_w_m2),
                           ("heat_kwh", m.heat_energy_kwh), ("open_fraction", fraction),
                           ("commanded", commanded_fraction is not None),
                           ("connection_lost", lost), ("blinds_open", events.blinds_open(t - 60)),
                           ("heating", m.supply_mode == "heating")):
            cols[key].append(value)
        if progress is not None and ((i + 1) % day_minutes == 0 or i + 1 == n):
            partial = _result(spec, cols, cycles, gateway, inputs, room, ledger_start_j,
                              step_periods, model, wall)
            progress(i + 1, n, partial)
    return _result(spec, cols, cycles, gateway, inputs, room, ledger_start_j, step_periods,
                   model, wall)


def _cycle(controller: RoomController, t: int, room: Room, supply: str) -> CycleRecord:
    state = room.state
    decision: Decision | None = controller.run_cycle(t, t)
    if decision is None:  # the instant was already run: cannot happen in a fresh loop
        raise RuntimeError(f"backtest: the cycle of {format_utc(t)} ran twice")
    plan = decision.plan
    return CycleRecord(
        t, decision.kind.value, decision.reason, decision.duty, controller.last_solve_ms,
        None if plan is None else 1000.0 * plan.solve_time_s,
        None if plan is None else plan.status, decision.degraded, supply, state.air_c,
        state.mass_c, state.neighbor_c, () if plan is None else plan.u_kwh,
        None if plan is None else plan.cost)


def _warm_up(spec: BacktestSpec, weather: WeatherSource, thermostat: Thermostat,
             inputs: _Inputs, store: Store, clock: list[float]) -> Room:
    """``warmup_days`` under the gateway's thermostat before the start; the controller listens
    and its grid rows of the last day go to the store."""
    room = Room(spec.params)
    controller = inputs.controller
    start = spec.start_s - round(spec.warmup_days * 1440) * STEP_S
    # the rows the controller restores: a day and an hour, or what its model reads further back
    # (the "mass" form's 36 hours), so that it decides from the first cycle
    history = HISTORY_PERIODS if controller is None else controller.history_periods
    keep_from = spec.start_s - history * BASE_PERIOD_S
    t = start
    while t < spec.start_s:
        mode = room.supply_mode_at(t)
        valve = thermostat.step(room.state.air_c, t, supply_mode=mode)
        sample = weather.sample(t)
        m = room.step(valve, sample, t)
        t += STEP_S
        clock[0] = float(t)
        if controller is not None and t >= keep_from - 2 * BASE_PERIOD_S:
            ambient_c = 0.5 * (sample.ambient_temperature_c
                               + weather.sample(t).ambient_temperature_c)
            inputs.sensors(t, _measured(_sensor_values(
                m.room_temperature_c, m.neighbor_temperature_c, ambient_c,
                m.solar_irradiance_w_m2, m.heat_energy_kwh), None, t))
            inputs.supply(t, room.supply_mode_at(t), every_period=t % BASE_PERIOD_S == 0)
            if t % BASE_PERIOD_S == 0 and t >= keep_from:
                store.record_cycle(controller.name, controller.inputs.grid_row(t), None)
    return room


def _result(spec: BacktestSpec, cols: dict[str, list[Any]], cycles: list[CycleRecord],
            gateway: MemoryGateway, inputs: _Inputs, room: Room, ledger_start_j: float,
            step_periods: tuple[int, ...], model: RoomModel | None, wall: float) -> BacktestRun:
    def floats(key: str) -> NDArray[np.float64]:
        return np.array(cols[key], dtype=np.float64)

    def flags(key: str) -> NDArray[np.bool_]:
        return np.array(cols[key], dtype=np.bool_)

    minutes = MinuteSeries(
        np.array(cols["time_s"], dtype=np.int64), floats("room_c"), floats("neighbor_c"),
        floats("ambient_c"), floats("solar_w_m2"), floats("heat_kwh"), floats("open_fraction"),
        flags("commanded"), flags("connection_lost"), flags("blinds_open"), flags("heating"))
    horizon = [] if model is None else [
        {"step_minutes": s.model.step_minutes, "arch": s.model.arch, "variant": s.model.variant}
        for s in model.horizon.steps]
    return BacktestRun(spec, minutes, tuple(cycles), GatewayCounters(**asdict(gateway.counters)),
                       inputs.rejected, (room.ledger.panel_j - ledger_start_j) / 3.6e6,
                       step_periods, time.perf_counter() - wall, horizon)


def room_state_of(record: CycleRecord) -> RoomState:
    """The room's node temperatures recorded with a cycle."""
    return RoomState(record.air_c, record.mass_c, record.neighbor_c)
