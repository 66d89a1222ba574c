"""Bad input through the real broker to a running ``serve``, property-based: 10,000 malformed
payloads to a room's sensor, supply-mode and forecast topics while a clean source keeps sending
good signals to that room and to its twin, a second room of the same process with the same
models, history and signals but no junk.

Each payload has one fault whose reason is known by construction: empty, not UTF-8, not JSON
(nested too deep, numbers of 5000 digits), wrong types, missing or unknown fields, NaN and
infinities, values out of range (kelvin for celsius, kilowatts, 1e300), timestamps that are not
ISO 8601 with a zone, stale, in the future, repeated (duplicate), older than the last
(out of order), oversized, unknown sensors, forecasts of mismatched lengths, unordered,
irregular, stale or future. Wrong units that stay inside the plausible range (a Fahrenheit
reading of 75 for a room) cannot be told from a hot room by any receiver; they are not junk here.

Shown: the service neither crashes nor stalls (every message is counted within moments of being
sent, cycles keep their pace); every rejection is counted under its reason in /metrics, and
nothing of the junk is accepted; rejections are logged at a bounded rate; every published duty
is a finite number in [0, 1]; and the room with the junk decides exactly as its twin does, cycle
by cycle (same mode, reason and duty), so the junk changed nothing of the decision.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import paho.mqtt.client as mqtt
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from paho.mqtt.enums import CallbackAPIVersion

from conftest import Broker
from contract_gateway import ContractGateway
from live_site import LiveSite, live_site
from local_broker import BrokerAddress
from models.signals import SENSOR_NAMES
from models.timebase import format_utc
from service.store import Store
from service.topics import SENSOR_RANGES, forecast_payload, sensor_payload, supply_mode_payload
from service_harness import TOKEN, TimeBase, wait_for

pytestmark = pytest.mark.slow  # a real serve or many generated files: 10-60 s

SPEED = 240.0
BATCH = 100
BATCHES = 100  # 10,000 payloads
#: simulated seconds around a cycle instant without junk in flight (a batch takes < 1 s wall)
QUIET_BEFORE_S, QUIET_AFTER_S = 300.0, 60.0
JUNK_BASE = "icnn-mpc/fuzz/junk"
TWIN_BASE = "icnn-mpc/fuzz/twin"


# -- the clean source ----------------------------------------------------------------------------

@dataclass
class Source:
    """Publishes the good signals of both rooms, and the junk, through one client: per topic the
    broker keeps the order of publication, so junk that repeats a good timestamp reaches the
    service after the good reading it repeats."""

    broker: BrokerAddress
    clock: TimeBase
    last_ts: dict[str, float] = field(default_factory=dict)
    supply_ts: float = 0.0
    good_sent: int = 0
    junk_sent: int = 0

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.client = mqtt.Client(callback_api_version=CallbackAPIVersion.VERSION2,
                                  client_id="fuzz-source", protocol=mqtt.MQTTv5)
        self.client.max_inflight_messages_set(200)
        self.client.connect(self.broker.host, self.broker.port)
        self.client.loop_start()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def publish(self, topic: str, payload: bytes, junk: bool, retain: bool = False) -> None:
        self.client.publish(topic, payload, qos=1, retain=retain)
        if junk:
            self.junk_sent += 1
        else:
            self.good_sent += 1

    @staticmethod
    def room_c(t: float) -> float:
        return 24.6 + 0.4 * math.sin(2 * math.pi * t / 86400)

    def _good(self, t: float) -> None:
        values = {"room_temperature": self.room_c(t), "neighbor_temperature": 24.0,
                  "ambient_temperature": ContractGateway.ambient_c(t),
                  "solar_irradiance": ContractGateway.solar_w_m2(t), "heat_energy": -0.001}
        with self._lock:
            for name, value in values.items():
                for base in (JUNK_BASE, TWIN_BASE):
                    self.publish(f"{base}/sensor/{name}", sensor_payload(round(value, 4), t),
                                 junk=False)
                self.last_ts[name] = t

    def _forecast(self, t0: float) -> None:
        ends = [t0 + 1200 * k for k in range(1, 76)]
        payload = forecast_payload(ends, [round(ContractGateway.ambient_c(e), 3) for e in ends],
                                   [round(ContractGateway.solar_w_m2(e - 600), 2) for e in ends])
        with self._lock:
            for base in (JUNK_BASE, TWIN_BASE):
                self.publish(f"{base}/forecast/weather", payload, junk=False)

    def start(self) -> Source:
        now = self.clock.now_s()
        with self._lock:
            self.supply_ts = math.floor(now)
            for base in (JUNK_BASE, TWIN_BASE):
                self.publish(f"{base}/sensor/supply_mode",
                             supply_mode_payload("cooling", self.supply_ts), junk=False)
        self._forecast(math.floor(now / 1200) * 1200)
        self._thread.start()
        return self

    def _run(self) -> None:
        # readings stamped 20 s past each minute: none is stamped near a cycle instant, so both
        # rooms have the same readings when a cycle runs
        t = math.floor(self.clock.now_s() / 60) * 60 + 20
        while not self._stop.is_set():
            wait = self.clock.wall_s_for(t) - time.time()
            if wait > 0 and self._stop.wait(wait):
                return
            self._good(t)
            if t % 1200 == 620:
                self._forecast(t - 620)
            t += 60

    def pause(self) -> None:
        """No more readings; the client stays connected (what was published still arrives)."""
        self._stop.set()
        self._thread.join(timeout=5)

    def stop(self) -> None:
        self.pause()
        self.client.disconnect()
        self.client.loop_stop()


# -- the junk ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Junk:
    """One malformed payload: where it goes, why it must be refused, and how to make it from
    the state of the source (the controller's clock, the last good timestamps)."""

    kind: str  # sensor, supply_mode, forecast
    reason: str
    topic: str  # below the room's base
    spec: tuple[Any, ...]


TS = "<now>"
TEXT = st.text(max_size=30)
JSON_JUNK = st.one_of(st.none(), st.booleans(), st.text(max_size=10),
                      st.lists(st.integers(), max_size=3), st.dictionaries(
                          st.text(max_size=5), st.integers(), max_size=2))
NOT_ISO = st.one_of(TEXT.map(lambda s: "x" + s), st.integers(0, 2 * 10**9),
                    st.sampled_from(["2021-07-05T10:00:00", "2021-07-05 10:00", "0001-01-01T00:00"
                                     ":00+14:00", "9999-12-31T23:59:59-14:00", "1625479200",
                                     "2021-13-01T00:00:00Z", ""]))


def _not_utf8(draw: st.DrawFn) -> bytes:
    return b"\xff" + draw(st.binary(max_size=40))


def _not_json(draw: st.DrawFn) -> bytes:
    return draw(st.one_of(TEXT.map(lambda s: ("{{" + s).encode()),
                          st.just(b"[" * 50_000), st.just(b"9" * 5000),
                          st.just(b'{"value": 1,}'), st.just(b"'23.4'")))


@st.composite
def sensor_junk(draw: st.DrawFn) -> Junk:
    name = draw(st.sampled_from(SENSOR_NAMES))
    lo, hi = SENSOR_RANGES[name]
    good = (lo + hi) / 2
    topic = f"sensor/{name}"
    reason = draw(st.sampled_from([
        "empty", "not_utf8", "not_json", "wrong_type", "wrong_type", "missing_field",
        "unknown_field", "not_finite", "out_of_range", "out_of_range", "bad_timestamp",
        "bad_timestamp", "unknown_sensor", "stale", "future", "duplicate", "duplicate",
        "out_of_order"]))
    # a megabyte each: a few dozen in a run (hypothesis draws the ends of a range often, so the
    # rare case is a value in the middle)
    if draw(st.integers(0, 299)) == 137:
        reason = "oversized"
    if reason == "empty":
        return Junk("sensor", reason, topic, ("raw", b""))
    if reason == "not_utf8":
        return Junk("sensor", reason, topic, ("raw", _not_utf8(draw)))
    if reason == "not_json":
        return Junk("sensor", reason, topic, ("raw", _not_json(draw)))
    if reason == "oversized":
        return Junk("sensor", reason, topic, ("raw", b" " * 1_000_001))
    if reason == "wrong_type":
        body = draw(st.one_of(
            st.sampled_from(["23.4", "NaN", "", "24 C"]).map(lambda v: {"value": v, "ts": TS}),
            st.sampled_from([True, None, [23.4], {"c": 23.4}]).map(
                lambda v: {"value": v, "ts": TS}),
            st.sampled_from(['"23.4"', "[23.4]", "true", "null", '"cooling"'])))
        return Junk("sensor", reason, topic, ("json", body))
    if reason == "missing_field":
        body = draw(st.sampled_from([{"value": good}, {"ts": TS}, {}]))
        return Junk("sensor", reason, topic, ("json", body))
    if reason == "unknown_field":
        key = draw(st.text(min_size=1, max_size=8).filter(lambda k: k not in ("value", "ts")))
        return Junk("sensor", reason, topic, ("json", {"value": good, "ts": TS,
                                                       key: draw(JSON_JUNK)}))
    if reason == "not_finite":
        token = draw(st.sampled_from(["NaN", "Infinity", "-Infinity", "1e400", "-1e999"]))
        bare = draw(st.booleans())
        raw = token if bare else f'{{"value": {token}, "ts": "{TS}"}}'
        return Junk("sensor", reason, topic, ("text", raw))
    if reason == "out_of_range":
        value = draw(st.one_of(
            st.floats(min_value=hi, exclude_min=True, allow_infinity=False, allow_nan=False),
            st.floats(max_value=lo, exclude_max=True, allow_infinity=False, allow_nan=False),
            st.just(good + 273.15 if hi < 273 else hi * 1000.0),  # kelvin, or kW for W
            st.integers(10**15, 2**70), st.integers(-(2**70), -(10**15))))  # past 64 bits too
        bare = draw(st.booleans())
        return Junk("sensor", reason, topic, ("json", value if bare else
                                              {"value": value, "ts": TS}))
    if reason == "bad_timestamp":
        return Junk("sensor", reason, topic, ("json", {"value": good, "ts": draw(NOT_ISO)}))
    if reason == "unknown_sensor":
        other = draw(st.text(alphabet="abcdefghijklmnopqrstuvwxyz_ABC0123456789", min_size=1,
                             max_size=20).filter(lambda n: n not in (*SENSOR_NAMES,
                                                                     "supply_mode")))
        return Junk("sensor", reason, f"sensor/{other}", ("json", {"value": good, "ts": TS}))
    # stale, future, duplicate, out_of_order: a plausible value at the wrong time
    return Junk("sensor", reason, topic, ("timed", name, good))


@st.composite
def supply_junk(draw: st.DrawFn) -> Junk:
    topic = "sensor/supply_mode"
    reason = draw(st.sampled_from(["empty", "not_utf8", "not_json", "wrong_type", "bad_value",
                                   "bad_value", "missing_field", "unknown_field",
                                   "bad_timestamp", "future", "duplicate", "out_of_order"]))
    if reason == "empty":
        return Junk("supply_mode", reason, topic, ("raw", b""))
    if reason == "not_utf8":
        return Junk("supply_mode", reason, topic, ("raw", _not_utf8(draw)))
    if reason == "not_json":
        return Junk("supply_mode", reason, topic, ("raw", _not_json(draw)))
    if reason == "wrong_type":
        return Junk("supply_mode", reason, topic,
                    ("text", draw(st.sampled_from(["1", "[]", "null", "true", "2.5"]))))
    if reason == "bad_value":
        value = draw(st.one_of(st.sampled_from(["COOLING", "heat", "", "auto", 1, None]),
                               TEXT.filter(lambda s: s not in ("cooling", "heating", "off"))))
        bare = isinstance(value, str) and draw(st.booleans())
        return Junk("supply_mode", reason, topic, ("json", value if bare else
                                                   {"value": value, "ts": TS}))
    if reason == "missing_field":
        return Junk("supply_mode", reason, topic,
                    ("json", draw(st.sampled_from([{"value": "cooling"}, {"ts": TS}, {}]))))
    if reason == "unknown_field":
        return Junk("supply_mode", reason, topic,
                    ("json", {"value": "cooling", "ts": TS, "source": "fuzz"}))
    if reason == "bad_timestamp":
        return Junk("supply_mode", reason, topic, ("json", {"value": "heating",
                                                            "ts": draw(NOT_ISO)}))
    return Junk("supply_mode", reason, topic, ("supply_timed",))


@st.composite
def forecast_junk(draw: st.DrawFn) -> Junk:
    topic = "forecast/weather"
    reason = draw(st.sampled_from([
        "empty", "not_utf8", "not_json", "wrong_type", "missing_field", "unknown_field",
        "length_mismatch", "not_increasing", "wrong_length", "out_of_range", "not_finite",
        "bad_timestamp", "stale", "future", "irregular"]))
    if reason == "empty":
        return Junk("forecast", reason, topic, ("raw", b""))
    if reason == "not_utf8":
        return Junk("forecast", reason, topic, ("raw", _not_utf8(draw)))
    if reason == "not_json":
        return Junk("forecast", reason, topic, ("raw", _not_json(draw)))
    n = draw(st.integers(2, 30))
    big = draw(st.integers(0, 39)) == 17  # 10,001 steps (300 kB): rarely
    return Junk("forecast", reason, topic, ("forecast", n, draw(st.integers(0, 10**6)), big))


JUNK = st.one_of(sensor_junk(), sensor_junk(), supply_junk(), forecast_junk())


def render(junk: Junk, source: Source, now_s: float) -> bytes:
    """The payload of ``junk`` at simulated time ``now_s``."""
    stamp = format_utc(now_s)
    kind = junk.spec[0]
    if kind == "raw":
        return bytes(junk.spec[1])
    if kind == "text":
        return str(junk.spec[1]).replace(TS, stamp).encode()
    if kind == "json":
        return json.dumps(junk.spec[1]).replace(TS, stamp).encode()
    if kind == "timed":
        _, name, value = junk.spec
        last = source.last_ts[name]
        ts = {"stale": now_s - 3600, "future": now_s + 86400, "duplicate": last,
              "out_of_order": last - 1}[junk.reason]
        return sensor_payload(value, ts)
    if kind == "supply_timed":
        ts = {"future": now_s + 86400, "duplicate": source.supply_ts,
              "out_of_order": source.supply_ts - 1}[junk.reason]
        return supply_mode_payload("heating", ts)
    _, n, seed, big = junk.spec
    start = math.floor(now_s / 1200) * 1200
    ts = [start + 1200 * k for k in range(1, n + 1)]
    amb, sun = [20.0] * n, [100.0] * n
    body: dict[str, Any] = {"ts": [format_utc(t) for t in ts], "ambient_temperature": amb,
                            "solar_irradiance": sun}
    r = junk.reason
    i = seed % n
    if r == "wrong_type":
        return [b"[]", b"5", b'"ts"', b'{"ts": "x", "ambient_temperature": [1], '
                b'"solar_irradiance": [1]}'][seed % 4]
    if r == "missing_field":
        del body[["ts", "ambient_temperature", "solar_irradiance"][seed % 3]]
    elif r == "unknown_field":
        body["pressure_hpa"] = [1013.0] * n
    elif r == "length_mismatch":
        body["solar_irradiance"] = sun[:-1]
    elif r == "not_increasing":
        body["ts"][i], body["ts"][(i + 1) % n] = body["ts"][(i + 1) % n], body["ts"][i]
    elif r == "wrong_length":
        body = {"ts": [], "ambient_temperature": [], "solar_irradiance": []} if not big else {
            "ts": [format_utc(start + 1200 * k) for k in range(1, 10_002)],
            "ambient_temperature": [20.0] * 10_001, "solar_irradiance": [0.0] * 10_001}
    elif r == "out_of_range":
        body["ambient_temperature"][i] = 293.15  # kelvin
        if seed % 2:
            body["ambient_temperature"][i], body["solar_irradiance"][i] = 20.0, -5.0
    elif r == "not_finite":
        text = json.dumps(body)
        return text.replace("100.0", "NaN", 1).encode() if seed % 2 else \
            text.replace("20.0", "Infinity", 1).encode()
    elif r == "bad_timestamp":
        body["ts"][i] = ["noon", "2021-07-05T10:00:00", "1625479200"][seed % 3]
    elif r == "stale":
        body["ts"] = [format_utc(t - 86400) for t in ts]
    elif r == "future":
        body["ts"] = [format_utc(t + 7 * 86400) for t in ts]
    elif r == "irregular":
        ts[-1] += 600 if seed % 2 and n > 2 else 7  # two steps of 1800 s would be regular
        body["ts"] = [format_utc(t) for t in ts]
    return json.dumps(body).encode()


# -- the run -------------------------------------------------------------------------------------

def _counts(metrics: dict[str, float], prefix: str) -> Counter[tuple[str, ...]]:
    out: Counter[tuple[str, ...]] = Counter()
    for key, value in metrics.items():
        if key.startswith(prefix + "{"):
            labels = dict(part.split("=") for part in key[len(prefix) + 1:-1].split(","))
            out[tuple(v.strip('"') for _, v in sorted(labels.items()))] = int(value)
    return out


@pytest.fixture
def site(mosquitto_broker: Broker, model_pair: list[Path], tmp_path: Path) -> Iterator[LiveSite]:
    """The junk room and its twin, with the same models and history; no gateway (the source
    publishes their signals)."""
    with live_site(mosquitto_broker, tmp_path, name="fuzz", start="2021-07-05T10:02:00Z",
                   speed=SPEED, models=model_pair, bases={"junk": JUNK_BASE, "twin": TWIN_BASE},
                   room_c=24.6, gateways=False) as s:
        yield s


def test_ten_thousand_malformed_payloads_change_nothing(site: LiveSite) -> None:
    clock, recorder, store = site.clock, site.recorder, site.store
    # readings every simulated minute, stale after ten: a service busy with junk for a moment
    # (a second of wall time is four simulated minutes) must not turn good readings stale
    serve = site.serve(site.config(room={"sensor_interval_s": 300}))
    serve.wait_healthy()
    wait_for(lambda: serve.http.get("/ready").json()["broker_connected"], 10, "the broker")
    time.sleep(0.5)  # its subscriptions acknowledged
    source = Source(site.broker, clock).start()
    source_from = clock.now_s()  # a cycle before it (a slow start) has no readings yet
    expected: Counter[tuple[str, str]] = Counter()
    batch_waits: list[float] = []

    def processed() -> int:
        m = serve.metrics()
        return int(sum(v for k, v in m.items() if k.startswith(
            ("icnn_mpc_accepted_payloads_total{", "icnn_mpc_rejected_payloads_total{"))))

    @settings(max_examples=BATCHES, deadline=None, database=None, derandomize=True,
              phases=[Phase.generate], suppress_health_check=list(HealthCheck))
    @given(batch=st.lists(JUNK, min_size=BATCH, max_size=BATCH))
    def send(batch: list[Junk]) -> None:
        # no junk in flight while a cycle reads its snapshot: both rooms then have processed the
        # same good readings by then, and the twins differ only if junk was accepted (a flood
        # that delays good readings past a cycle is a matter of latency, not of checking)
        wait_for(lambda: QUIET_AFTER_S < clock.now_s() % 1200 < 1200 - QUIET_BEFORE_S,
                 1200 / SPEED, "a moment clear of a cycle")
        for junk in batch:
            # the source's lock: no good reading between a timestamp read and the junk after it
            with source._lock:
                payload = render(junk, source, clock.now_s())
                source.publish(f"{JUNK_BASE}/{junk.topic}", payload, junk=True)
            expected[(junk.kind, junk.reason)] += 1
        assert serve.proc.poll() is None, serve.output()[-3000:]
        started = time.monotonic()
        target = source.good_sent + source.junk_sent
        wait_for(lambda: processed() >= target, 10, "the service to count every message")
        batch_waits.append(time.monotonic() - started)

    try:
        wait_for(lambda: clock.now_s() > clock.start_s + 1200 + 300, 30, "the first cycle")
        fuzz_from = clock.now_s()
        wall_from = time.monotonic()
        send()
        fuzz_wall_s = time.monotonic() - wall_from
        fuzz_to = clock.now_s()
        # one more cycle after the junk, to see the pace kept
        wait_for(lambda: clock.now_s() > fuzz_to + 1300, 10, "a cycle after the junk")
        # the counts are compared with what was sent: nothing may be in flight when they are read
        source.pause()
        wait_for(lambda: processed() >= source.good_sent + source.junk_sent, 10,
                 "the service to count the last readings")
        metrics = serve.metrics()
        health = serve.http.get("/health").status_code
    finally:
        source.stop()
        code = serve.stop()
    assert code == 0 and health == 200
    log = serve.output()
    assert "Traceback" not in log and TOKEN not in log

    sent = sum(expected.values())
    assert sent == BATCH * BATCHES
    rejected = _counts(metrics, "icnn_mpc_rejected_payloads_total")
    accepted = _counts(metrics, "icnn_mpc_accepted_payloads_total")
    print(f"{sent} payloads in {fuzz_wall_s:.1f} s, {sum(batch_waits):.1f} s of it waiting for "
          f"the service's count; slowest batch counted {max(batch_waits) * 1000:.0f} ms after "
          "its last payload; rejected by reason:")
    for (kind, reason), n in sorted(rejected.items()):
        print(f"  {kind:12s} {reason:15s} {n:6d}")
    # every junk payload rejected under its reason, nothing else rejected, nothing accepted
    assert sorted(rejected.items()) == sorted(expected.items())
    assert sum(accepted.values()) == source.good_sent

    # logged at a bounded rate: at most 5 lines per reason and minute, and a summary line
    lines = [line for line in log.splitlines() if "rejected payload:" in line]
    minutes = 1 + math.ceil(fuzz_wall_s / 60)
    assert 0 < len(lines) <= 5 * len(expected) * minutes

    # no duty outside [0, 1] and no non-finite number was ever published
    commands = recorder.commands()
    assert commands and all(isinstance(c["duty"], float | int) and math.isfinite(c["duty"])
                            and 0.0 <= c["duty"] <= 1.0 for c in commands)

    # the junk room decided exactly as its twin, every cycle during and after the junk
    s = Store(store)
    junk = s.decisions("junk", int(fuzz_from) - 1200, 2**40)
    twin = s.decisions("twin", int(fuzz_from) - 1200, 2**40)
    s.close()
    assert len(junk) >= math.floor((fuzz_to - fuzz_from) / 1200) + 1
    assert [(d.time_s, d.mode, d.reason, d.duty) for d in junk] == \
        [(d.time_s, d.mode, d.reason, d.duty) for d in twin]
    assert all(d.mode == "mpc" for d in junk if d.time_s > source_from), \
        [d.reason for d in junk]
    stamps = [d.time_s for d in junk]
    assert stamps == list(range(stamps[0], stamps[-1] + 1, 1200))  # the pace kept
