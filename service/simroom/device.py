"""The simulated UMAR room as an MQTT device: the stand-in for the site gateway and its room.

Once per simulated minute the device takes the valve command in force (the latest accepted
``valve/command`` still valid by ``valid_until`` and the MQTT message expiry, unless a
lost-connection disturbance is on; else its thermostat, stepped every minute either way), turns it
into the minute's open share (:func:`models.room.valve.pwm_open_fraction`) and steps the
:class:`~models.room.plant.Room`. Every ``publish_interval_s`` it publishes the five sensors
stamped with the end of the interval (a first, incomplete interval is not published); every
``forecast_interval_s`` the retained weather forecast (``forecast_horizon_s`` ahead, at 20-minute
steps) and the retained supply mode (also when it changes).

Commands follow the gateway's rule of the contract (:func:`service.topics.judge_valve_command`,
``docs/mqtt-contract.md``): malformed, expired, future and stale ones are logged and counted,
never executed. All timestamps are in the simulated time base of :mod:`service.clock`.
"""

from __future__ import annotations

import logging
import math
import socket
import ssl
import threading
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import paho.mqtt.client as mqtt
from paho.mqtt.enums import CallbackAPIVersion
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties

from models.control.comfort import ComfortBand
from models.errors import ConfigError, DataError
from models.room.disturbances import DisturbanceProcess, Disturbances, SensorFaults
from models.room.plant import STEP_S, Room, RoomParameters, WeatherSample
from models.room.thermostat import Thermostat
from models.room.valve import ValveCommand
from models.signals import SENSOR_NAMES
from models.timebase import BASE_PERIOD_S, format_utc
from models.weather.files import read_weather
from models.weather.forecast import ForecastError, perfect_forecast
from models.weather.series import WeatherSeries, resample, weather_for_period
from models.weather.synthetic import synthetic_weather
from service.clock import SimClock
from service.topics import (
    FORECAST_QOS,
    VALVE_COMMAND_QOS,
    PayloadError,
    Topics,
    forecast_payload,
    judge_valve_command,
    parse_valve_command,
    sensor_payload,
    supply_mode_payload,
)

log = logging.getLogger(__name__)

_DAY_S = 86400
_DECIMALS = {"room_temperature": 4, "neighbor_temperature": 4, "ambient_temperature": 3,
             "solar_irradiance": 2, "heat_energy": 7}


@dataclass(frozen=True)
class SimRoomSettings:
    """Where the device connects, as whom, and how often it speaks.

    ``username`` and ``password`` log in to a broker with password authentication (the
    ``simroom`` user of ``deploy/mosquitto/acl``); the password is left out of ``repr``. With
    ``tls`` the connection is encrypted and the broker's certificate verified against
    ``ca_file`` (default: the system's certificate authorities) and the host name.
    """

    host: str = "127.0.0.1"
    port: int = 1883
    base: str = "icnn-mpc/nest/umar"
    username: str | None = None
    password: str | None = field(default=None, repr=False)
    tls: bool = False
    ca_file: Path | None = None
    publish_interval_s: int = 60
    forecast_interval_s: int = BASE_PERIOD_S
    forecast_horizon_s: int = 25 * 3600
    forecast_step_s: int = BASE_PERIOD_S
    forecast_error: ForecastError = field(default_factory=ForecastError)
    seed: int = 0
    warmup_days: float = 1.0
    keepalive_s: int = 30
    connect_timeout_s: float = 10.0
    client_id: str | None = None

    def __post_init__(self) -> None:
        Topics(self.base)
        if not 0 < self.port < 65536:
            raise ConfigError(f"sim-room: port must be in 1..65535, got {self.port}")
        if self.username is not None and not self.username:
            raise ConfigError("sim-room: username must not be empty")
        if self.password is not None and self.username is None:
            raise ConfigError("sim-room: a broker password needs a username")
        if self.ca_file is not None:
            if not self.tls:
                raise ConfigError("sim-room: ca_file is only used with tls")
            if not self.ca_file.is_file():
                raise ConfigError(f"sim-room: ca_file {self.ca_file} is not a file")
        for key in ("publish_interval_s", "forecast_interval_s", "forecast_step_s"):
            value = getattr(self, key)
            if value <= 0 or value % STEP_S:
                raise ConfigError(f"sim-room: {key} must be a positive number of whole minutes, "
                                  f"got {value}")
        if self.forecast_horizon_s < self.forecast_step_s:
            raise ConfigError("sim-room: forecast_horizon_s must be at least forecast_step_s")
        if not 0.0 <= self.warmup_days <= 30.0:
            raise ConfigError(f"sim-room: warmup_days must be in [0, 30], got {self.warmup_days}")


class WeatherSource:
    """1-minute weather for any simulated day: from a file (mapped by the rule of
    :func:`models.weather.series.weather_for_period`) or synthetic of ``seed``; a few days are
    cached."""

    def __init__(self, path: str | Path | None = None, seed: int = 0) -> None:
        self._file = read_weather(path) if path is not None else None
        self._seed = seed
        self._days: dict[int, tuple[list[float], list[float], WeatherSeries]] = {}
        self.description = str(path) if path is not None else f"synthetic (seed {seed})"

    def _day(self, day: int) -> tuple[list[float], list[float], WeatherSeries]:
        cached = self._days.get(day)
        if cached is None:
            start = day * _DAY_S
            if self._file is None:
                series = synthetic_weather(start, 1, self._seed)
            else:
                series = self._file_day(self._file, start)
            cached = (series.ambient_temperature_c.tolist(),
                      series.solar_irradiance_w_m2.tolist(), series)
            if len(self._days) >= 4:
                self._days.pop(min(self._days))
            self._days[day] = cached
        return cached

    @staticmethod
    def _file_day(weather: WeatherSeries, start: int) -> WeatherSeries:
        # a coarse file is mapped with a step of margin, so that resampling to minutes
        # interpolates across midnight; at the very end of a file without it
        if weather.step_s != STEP_S:
            pad = weather.step_s
            try:
                mapped = weather_for_period(weather, start - pad, start + _DAY_S + pad)
                return resample(mapped, STEP_S).window(start, start + _DAY_S)
            except DataError:
                pass
        mapped = weather_for_period(weather, start, start + _DAY_S)
        return resample(mapped, STEP_S).window(start, start + _DAY_S)

    def sample(self, time_s: int) -> WeatherSample:
        """The weather during the minute starting at ``time_s``."""
        temps, ghis, _ = self._day(time_s // _DAY_S)
        i = (time_s % _DAY_S) // STEP_S
        return WeatherSample(temps[i], ghis[i])

    def series(self, start_s: int, end_s: int) -> WeatherSeries:
        """1-minute weather over whole days covering [start_s, end_s)."""
        days = [self._day(d)[2] for d in range(start_s // _DAY_S, -(-end_s // _DAY_S))]
        return WeatherSeries(
            np.concatenate([d.time_s for d in days]),
            np.concatenate([d.ambient_temperature_c for d in days]),
            np.concatenate([d.solar_irradiance_w_m2 for d in days]),
            STEP_S,
        )


@dataclass
class DeviceCounters:
    """What the device did; read them through :meth:`SimRoomDevice.counters`."""

    minutes: int = 0
    sensor_messages: int = 0
    sensor_dropouts: int = 0
    forecasts: int = 0
    commands_accepted: int = 0
    commands_rejected: int = 0
    commands_expired: int = 0
    commands_stale: int = 0
    minutes_commanded: int = 0
    minutes_fallback: int = 0


@dataclass(frozen=True)
class _HeldCommand:
    command: ValveCommand
    ts_s: float
    seq: int
    mode: str


class SimRoomDevice:
    """The room behind an MQTT connection; :meth:`run` until ``stop`` is set.

    settings : where it connects and how often it speaks
    clock : the run's shared time base
    params : the simulated room (default: UMAR)
    band : the thermostat's setpoints
    disturbances : the events (default: none)
    weather : the weather source (default: synthetic weather of ``settings.seed``)
    """

    def __init__(
        self,
        settings: SimRoomSettings,
        clock: SimClock,
        *,
        params: RoomParameters | None = None,
        band: ComfortBand | None = None,
        disturbances: Disturbances | None = None,
        weather: WeatherSource | None = None,
    ) -> None:
        self.settings = settings
        self.clock = clock
        self.topics = Topics(settings.base)
        self.params = params or RoomParameters()
        self.weather = weather or WeatherSource(None, settings.seed)
        self._disturbances = disturbances or Disturbances()
        self._thermostat = Thermostat(band)
        self._lock = threading.Lock()
        self._held: _HeldCommand | None = None
        self._counters = DeviceCounters()
        self._connected = threading.Event()
        self._answered = threading.Event()  # the broker's first CONNACK, accepted or not
        self._refused: str | None = None

    def counters(self) -> DeviceCounters:
        """A copy of the counters."""
        with self._lock:
            return DeviceCounters(**vars(self._counters))

    # -- MQTT callbacks (network thread) ---------------------------------------------------------

    def _on_connect(self, client: mqtt.Client, userdata: Any, flags: Any, reason: Any,
                    properties: Any) -> None:
        if reason.is_failure:
            log.error("broker refused the connection: %s", reason)
            if not self._answered.is_set():
                self._refused = str(reason)
            self._answered.set()
            return
        self._answered.set()
        client.subscribe(self.topics.valve_command, qos=VALVE_COMMAND_QOS)
        self._connected.set()
        log.info("connected to %s:%d, base %s", self.settings.host, self.settings.port,
                 self.topics.base)

    def _on_disconnect(self, client: mqtt.Client, userdata: Any, flags: Any, reason: Any,
                       properties: Any) -> None:
        self._connected.clear()
        if reason.is_failure:
            log.warning("disconnected from the broker (%s); reconnecting", reason)

    def _on_message(self, client: mqtt.Client, userdata: Any, message: mqtt.MQTTMessage) -> None:
        if message.topic != self.topics.valve_command:
            return
        try:
            self._accept(message)
        except Exception:  # a bad message must never stop the device
            log.exception("valve command: unexpected error")
            with self._lock:
                self._counters.commands_rejected += 1

    def _accept(self, message: mqtt.MQTTMessage) -> None:
        now = self.clock.now_s()
        try:
            payload = parse_valve_command(message.payload)
        except PayloadError as exc:
            log.warning("rejected valve command: %s", exc)
            with self._lock:
                self._counters.commands_rejected += 1
            return
        expiry = getattr(message.properties, "MessageExpiryInterval", None)
        # the broker forwards the remaining wall-clock seconds: simulated ones at our speed
        expiry_s = None if expiry is None else float(expiry) * self.clock.speed
        tolerance_s = 300.0 + self.clock.speed
        with self._lock:
            held = self._held
            verdict, ts_s, valid_until_s = judge_valve_command(
                payload, now, None if held is None else (held.ts_s, held.seq), expiry_s,
                tolerance_s)
            if verdict == "expired":
                log.warning("ignored valve command seq %d: expired at %s", payload.seq,
                            payload.valid_until)
                self._counters.commands_expired += 1
                return
            if verdict == "future":
                log.warning("rejected valve command seq %d: ts %s is in the future", payload.seq,
                            payload.ts)
                self._counters.commands_rejected += 1
                return
            if verdict == "stale":
                assert held is not None
                log.warning("ignored valve command seq %d of %s: not newer than the one held "
                            "(seq %d)", payload.seq, payload.ts, held.seq)
                self._counters.commands_stale += 1
                return
            command = ValveCommand(float(payload.duty), payload.period_s, valid_until_s)
            self._held = _HeldCommand(command, ts_s, payload.seq, payload.mode)
            self._counters.commands_accepted += 1
        log.debug("valve command seq %d: duty %.3f until %s", payload.seq, payload.duty,
                  payload.valid_until)

    # -- the simulation loop ---------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        """Connect, simulate minute by minute until ``stop`` is set, disconnect.

        Raises
        ------
        ConnectionError
            The broker cannot be reached within ``connect_timeout_s``, or it refuses the
            first connection (wrong credentials, TLS failure).
        """
        s = self.settings
        t = int(self.clock.now_s() // STEP_S) * STEP_S
        events = DisturbanceProcess(self._disturbances, s.seed)
        room = self._warm_up(t, events)
        faults = SensorFaults(self._disturbances, s.seed, s.publish_interval_s)
        tls = self._tls_context() if s.tls else None
        client = self._client(tls)
        try:
            if tls is not None:
                self._check_tls(tls)
            client.connect(s.host, s.port, keepalive=s.keepalive_s)
        except OSError as exc:
            raise ConnectionError(f"cannot reach the MQTT broker at {s.host}:{s.port}: "
                                  f"{exc}") from exc
        client.loop_start()
        try:
            if not self._answered.wait(s.connect_timeout_s):
                raise ConnectionError(f"no answer from the MQTT broker at {s.host}:{s.port}")
            if self._refused is not None:
                who = f" as {s.username!r}" if s.username is not None else " without a username"
                raise ConnectionError(f"the MQTT broker at {s.host}:{s.port} refused the "
                                      f"connection{who}: {self._refused}")
            log.info("sim-room running: %s; weather %s", self.clock.describe(),
                     self.weather.description)
            self._publish_forecast(client, t - t % s.forecast_step_s)
            self._loop(client, room, events, faults, t, stop)
        finally:
            client.disconnect()
            client.loop_stop()
            log.info("sim-room stopped: %s", self.counters())

    def _tls_context(self) -> ssl.SSLContext:
        """Verifies the broker's certificate (against ``ca_file`` or the system's CAs) and its
        host name."""
        ca_file = self.settings.ca_file
        try:
            return ssl.create_default_context(cafile=str(ca_file) if ca_file else None)
        except (OSError, ssl.SSLError) as exc:
            raise ConfigError(f"sim-room: ca_file {ca_file}: {exc}") from None

    def _check_tls(self, context: ssl.SSLContext) -> None:
        """One TLS handshake of our own before paho's, whose failure paho would report with the
        socket of the failed handshake left open."""
        s = self.settings
        with socket.create_connection((s.host, s.port), timeout=s.connect_timeout_s) as raw, \
                context.wrap_socket(raw, server_hostname=s.host):
            pass

    def _client(self, tls: ssl.SSLContext | None) -> mqtt.Client:
        client_id = self.settings.client_id or f"icnn-mpc-sim-room-{uuid.uuid4().hex[:8]}"
        client = mqtt.Client(callback_api_version=CallbackAPIVersion.VERSION2,
                             client_id=client_id, protocol=mqtt.MQTTv5)
        client.on_connect = self._on_connect
        client.on_disconnect = self._on_disconnect
        client.on_message = self._on_message
        client.reconnect_delay_set(min_delay=1, max_delay=10)
        s = self.settings
        if s.username is not None:
            client.username_pw_set(s.username, s.password)
        if tls is not None:
            client.tls_set_context(tls)
        return client

    def _warm_up(self, t: int, events: DisturbanceProcess) -> Room:
        """A room whose state comes from ``warmup_days`` under the thermostat before ``t``."""
        room = Room(self.params)
        start = t - round(self.settings.warmup_days * 1440) * STEP_S
        air = room.state.air_c
        for minute_s in range(start, t, STEP_S):
            valve = self._thermostat.step(air, minute_s, supply_mode=room.supply_mode_at(minute_s))
            air = room.step(valve, self.weather.sample(minute_s), minute_s).room_temperature_c
        return Room(self.params, initial=room.state, blinds=events)

    def _loop(self, client: mqtt.Client, room: Room, events: DisturbanceProcess,
              faults: SensorFaults, t: int, stop: threading.Event) -> None:
        s = self.settings
        air = room.state.air_c
        energy_kwh = sun_sum = 0.0
        minutes = 0
        warned_behind_s = -math.inf
        published_supply: str | None = None
        while self.clock.sleep_until(t + STEP_S, stop):
            mode = room.supply_mode_at(t)
            fallback = self._thermostat.step(air, t, supply_mode=mode)
            with self._lock:
                held = self._held
            if held is not None and held.command.valid_at(t) and not events.connection_lost(t):
                fraction = held.command.open_fraction(t, t + STEP_S)
                commanded = True
            else:
                fraction = fallback
                commanded = False
            sample = self.weather.sample(t)
            m = room.step(fraction, sample, t)
            air = m.room_temperature_c
            energy_kwh += m.heat_energy_kwh
            sun_sum += m.solar_irradiance_w_m2
            minutes += 1
            t += STEP_S
            with self._lock:
                self._counters.minutes += 1
                if commanded:
                    self._counters.minutes_commanded += 1
                else:
                    self._counters.minutes_fallback += 1
            if t % s.publish_interval_s == 0:
                if minutes * STEP_S == s.publish_interval_s:
                    # ambient at the instant t, as in the measurement table and the forecast
                    ambient_c = 0.5 * (sample.ambient_temperature_c
                                       + self.weather.sample(t).ambient_temperature_c)
                    values = (m.room_temperature_c, m.neighbor_temperature_c, ambient_c,
                              sun_sum / minutes, energy_kwh)
                    self._publish_sensors(client, faults, t, values)
                else:  # the device started inside this interval: its sums are partial
                    log.info("sensor interval ending %s covers %d of its %d minutes: not "
                             "published", format_utc(t), minutes, s.publish_interval_s // STEP_S)
                energy_kwh = sun_sum = 0.0
                minutes = 0
            if t % s.forecast_interval_s == 0:
                self._publish_forecast(client, t)
            supply = room.supply_mode_at(t)
            if supply != published_supply or t % s.forecast_interval_s == 0:
                # retained, so a controller that starts later knows it at once
                client.publish(self.topics.supply_mode, supply_mode_payload(supply, t),
                               qos=1, retain=True)
                published_supply = supply
            behind_s = self.clock.now_s() - t
            if behind_s > 10 * STEP_S and t - warned_behind_s > 3600:
                log.warning("simulation %.0f s behind the clock: speed too high for this machine",
                            behind_s)
                warned_behind_s = t

    def _publish_sensors(self, client: mqtt.Client, faults: SensorFaults, t: int,
                         values: tuple[float, ...]) -> None:
        published = dropped = 0
        for name, value in zip(SENSOR_NAMES, values, strict=True):
            reading = faults.measure(name, value, t)
            if math.isnan(reading):
                dropped += 1
                continue
            value_rounded = round(reading, _DECIMALS[name])
            client.publish(self.topics.sensor(name), sensor_payload(value_rounded, t), qos=0)
            published += 1
        with self._lock:
            self._counters.sensor_messages += published
            self._counters.sensor_dropouts += dropped

    def _publish_forecast(self, client: mqtt.Client, t: int) -> None:
        s = self.settings
        n = -(-s.forecast_horizon_s // s.forecast_step_s)
        weather = self.weather.series(t, t + n * s.forecast_step_s)
        forecast = perfect_forecast(weather, t, s.forecast_horizon_s, s.forecast_step_s,
                                    error=s.forecast_error, seed=s.seed)
        payload = forecast_payload(
            forecast.time_s.tolist(),
            [round(x, 3) for x in forecast.ambient_temperature_c.tolist()],
            [round(x, 2) for x in forecast.solar_irradiance_w_m2.tolist()],
        )
        properties = Properties(PacketTypes.PUBLISH)  # type: ignore[no-untyped-call]
        # a forecast older than two of its intervals should not be delivered to a late subscriber
        properties.MessageExpiryInterval = max(
            1, math.ceil(2 * s.forecast_interval_s / self.clock.speed)
        )
        client.publish(self.topics.forecast_weather, payload, qos=FORECAST_QOS, retain=True,
                       properties=properties)
        with self._lock:
            self._counters.forecasts += 1
