"""A site gateway written from the MQTT contract alone (docs/mqtt-contract.md), for the tests.

It imports nothing of icnn-mpc (no models/, no service/): topics, payloads, PWM and the time base
are written out again here from the contract, so a test that runs the controller against it shows
that a third-party gateway works unchanged. Its room is a simple two-node RC model of its own,
with a sinusoidal day of weather.

Contract points it relies on:

- sensors ``<base>/sensor/<name>`` as ``{"value": v, "ts": "...Z"}`` every simulated minute,
  ``<base>/forecast/weather`` retained every 20 minutes (interval ends, 25 h at 20-minute steps);
- ``<base>/valve/command`` ``{"duty", "period_s", "mode", "seq", "ts", "valid_until"}``: the
  newest by (ts, seq) is held until ``valid_until`` (or its MQTT message expiry), and the valve is
  open for the first ``duty * period_s`` seconds of every period aligned to multiples of
  ``period_s``; without a valid command the gateway's own thermostat runs;
- simulated time ``start + speed * (wall - anchor)`` shared with the controller.
"""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime

import paho.mqtt.client as mqtt
from paho.mqtt.enums import CallbackAPIVersion
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties


def _iso(t: float) -> str:
    return datetime.fromtimestamp(math.floor(t), tz=UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def _parse(text: str) -> float:
    return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()


@dataclass
class GatewayLog:
    minutes: int = 0
    minutes_commanded: int = 0
    minutes_local_thermostat: int = 0
    commands: list[dict[str, object]] = field(default_factory=list)
    local_since: float | None = None
    temperatures: list[tuple[float, float]] = field(default_factory=list)
    cooling_kwh: float = 0.0


class ContractGateway:
    """The gateway and its room; :meth:`start` runs it on a thread until :meth:`stop`."""

    def __init__(self, host: str, port: int, base: str, start_s: float, speed: float,
                 anchor_wall_s: float, initial_c: float = 25.5) -> None:
        self.host, self.port, self.base = host, port, base
        self.start_s, self.speed, self.anchor = start_s, speed, anchor_wall_s
        self.air_c = initial_c
        self.mass_c = initial_c - 0.3
        self.publish_room_temperature = True
        self.log = GatewayLog()
        self._held: dict[str, object] | None = None
        self._held_until = -math.inf
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._local_open = False
        self.client = mqtt.Client(callback_api_version=CallbackAPIVersion.VERSION2,
                                  client_id=f"contract-gateway-{id(self)}", protocol=mqtt.MQTTv5)
        self.client.on_message = self._on_message
        self.client.on_connect = lambda c, *a: c.subscribe(f"{base}/valve/command", qos=1)

    def now_s(self) -> float:
        return self.start_s + self.speed * (time.time() - self.anchor)

    # -- weather of its own: a warm summer day ------------------------------------------------
    @staticmethod
    def ambient_c(t: float) -> float:
        hour = (t % 86400) / 3600.0
        return 24.0 + 6.0 * math.sin(2 * math.pi * (hour - 9.0) / 24.0)

    @staticmethod
    def solar_w_m2(t: float) -> float:
        hour = (t % 86400) / 3600.0
        return max(0.0, 800.0 * math.sin(math.pi * (hour - 6.0) / 14.0)) if 6 < hour < 20 else 0.0

    # -- commands ------------------------------------------------------------------------------
    def _on_message(self, client: mqtt.Client, userdata: object, msg: mqtt.MQTTMessage) -> None:
        try:
            cmd = json.loads(msg.payload.decode("utf-8"))
            duty, period = float(cmd["duty"]), int(cmd["period_s"])
            ts, until = _parse(cmd["ts"]), _parse(cmd["valid_until"])
            seq = int(cmd["seq"])
        except (ValueError, KeyError, TypeError, UnicodeDecodeError):
            return
        if not (0.0 <= duty <= 1.0 and period > 0):
            return
        expiry = getattr(msg.properties, "MessageExpiryInterval", None)
        now = self.now_s()
        if expiry is not None:
            until = min(until, now + float(expiry) * self.speed)
        with self._lock:
            self.log.commands.append({**cmd, "received_s": now})
            if until <= now:
                return
            held = self._held
            if held is not None and (ts, seq) <= (held["ts_s"], held["seq"]):  # type: ignore[operator]
                return
            self._held = {"duty": duty, "period_s": period, "ts_s": ts, "seq": seq,
                          "mode": cmd["mode"]}
            self._held_until = until

    def _open_fraction(self, t: float) -> tuple[float, bool]:
        with self._lock:
            held, until = self._held, self._held_until
        if held is not None and t < until:
            period = int(held["period_s"])  # type: ignore[call-overload]
            on_s = float(held["duty"]) * period  # type: ignore[arg-type]
            start = math.floor(t / period) * period
            open_s = max(0.0, min(t + 60.0, start + on_s) - t)
            if start + period < t + 60.0:  # the minute reaches into the next period
                open_s += max(0.0, min(t + 60.0, start + period + on_s) - (start + period))
            return min(1.0, open_s / 60.0), True
        # local thermostat: cool above 24.5 C, stop below 24.0 C
        if self.air_c >= 24.5:
            self._local_open = True
        elif self.air_c <= 24.0:
            self._local_open = False
        return (1.0 if self._local_open else 0.0), False

    # -- the loop --------------------------------------------------------------------------
    def start(self) -> ContractGateway:
        self.client.connect(self.host, self.port)
        self.client.loop_start()
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)
        self.client.disconnect()
        self.client.loop_stop()

    def _sleep_until(self, sim_t: float) -> bool:
        wall = self.anchor + (sim_t - self.start_s) / self.speed
        while not self._stop.is_set():
            remaining = wall - time.time()
            if remaining <= 0:
                return True
            self._stop.wait(min(remaining, 0.5))
        return False

    def _publish(self, topic: str, body: dict[str, object], retain: bool = False,
                 expiry_s: int | None = None) -> None:
        props = None
        if expiry_s is not None:
            props = Properties(PacketTypes.PUBLISH)  # type: ignore[no-untyped-call]
            props.MessageExpiryInterval = expiry_s
        self.client.publish(topic, json.dumps(body), qos=1 if retain else 0, retain=retain,
                            properties=props)

    def _forecast(self, t: float) -> None:
        ends = [t + 1200 * k for k in range(1, 76)]
        self._publish(f"{self.base}/forecast/weather", {
            "ts": [_iso(e) for e in ends],
            "ambient_temperature": [round(self.ambient_c(e), 3) for e in ends],
            "solar_irradiance": [round(self.solar_w_m2(e - 600), 2) for e in ends],
        }, retain=True, expiry_s=max(1, math.ceil(2400 / self.speed)))

    def _run(self) -> None:
        t = math.floor(self.now_s() / 60.0) * 60.0
        self._forecast(math.floor(t / 1200) * 1200)
        while self._sleep_until(t + 60.0):
            fraction, commanded = self._open_fraction(t)
            amb, sun = self.ambient_c(t), self.solar_w_m2(t)
            # two nodes: air 2e5 J/K, mass 2.5e6 J/K; panels 80 W/K against 18 C water
            panel_w = fraction * 80.0 * (18.0 - self.air_c)
            q_air = 13.0 * (amb - self.air_c) + 138.0 * (self.mass_c - self.air_c) \
                + 0.3 * sun + 80.0 + 0.4 * panel_w + 30.0 * (24.0 - self.air_c)
            q_mass = 138.0 * (self.air_c - self.mass_c) + 1.0 * (amb - self.mass_c) \
                + 0.3 * sun + 0.6 * panel_w
            self.air_c += 60.0 * q_air / 2.0e5
            self.mass_c += 60.0 * q_mass / 2.5e6
            t += 60.0
            energy_kwh = panel_w * 60.0 / 3.6e6
            with self._lock:
                log = self.log
                log.minutes += 1
                if commanded:
                    log.minutes_commanded += 1
                    log.local_since = None
                else:
                    log.minutes_local_thermostat += 1
                    log.local_since = t if log.local_since is None else log.local_since
                log.temperatures.append((t, self.air_c))
                log.cooling_kwh += -energy_kwh
            values = {"room_temperature": round(self.air_c, 4),
                      "neighbor_temperature": 24.0, "ambient_temperature": round(amb, 3),
                      "solar_irradiance": round(sun, 2), "heat_energy": round(energy_kwh, 7)}
            for name, value in values.items():
                if name == "room_temperature" and not self.publish_room_temperature:
                    continue
                self._publish(f"{self.base}/sensor/{name}", {"value": value, "ts": _iso(t)})
            if t % 1200 == 0:
                self._forecast(t)
