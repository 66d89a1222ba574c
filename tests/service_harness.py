"""Running the real service in tests: ``icnn-mpc serve`` and ``sim-room`` as processes on a shared
time base, stopped by their process ids, an MQTT recorder, a small trained model pair, a store
seeded with history, and free ports on 127.0.0.1 (the demo's :func:`~service.cli.demo.free_port`).
A broker of a test's own is in local_broker.py."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import paho.mqtt.client as mqtt
from paho.mqtt.enums import CallbackAPIVersion
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties

from service.cli.demo import free_port as free_port
from service.cli.demo import stop_process as stop_process

REPO = Path(__file__).resolve().parents[1]
TOKEN = "test-token-0123456789abcdef"


def wait_for(predicate: Callable[[], bool], timeout_s: float, what: str,
             every_s: float = 0.05) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(every_s)


def train_model_pair(out: Path, days: int = 90, seed: int = 1) -> list[Path]:
    """A 20-minute and a 180-minute picnn-mpc trained on simulated summer days (~15 s)."""
    from service.cli import main

    data = out / "data.csv"
    assert main(["simulate-data", "--out", str(data), "--start", "2021-05-01", "--days",
                 str(days), "--seed", str(seed), "--mode", "cooling"]) == 0
    paths = []
    for minutes in (20, 180):
        path = out / f"m{minutes}.json"
        assert main(["train", "--data", str(data), "--arch", "picnn", "--variant", "mpc",
                     "--step-minutes", str(minutes), "--out", str(path)]) == 0
        paths.append(path)
    return paths


def demo_model_pair(out: Path) -> list[Path]:
    """The demo's model pair in its cache ``out/models``, trained there (logs in ``out/logs``)
    where it is missing or made by another recipe."""
    from service.cli.demo import Children, cached_models, train_models

    found = cached_models(out / "models")
    if found is not None:
        return found
    (out / "logs").mkdir(parents=True, exist_ok=True)
    return train_models(out / "models", Children(out / "logs"), threading.Event())


def write_config(path: Path, *, broker_port: int, api_port: int, store: Path,
                 rooms: list[dict[str, Any]], site: str = "test",
                 sections: dict[str, dict[str, Any]] | None = None) -> Path:
    """A TOML configuration; ``sections`` adds keys to ``mqtt``, ``api`` or ``store``."""
    extra = sections or {}

    def keys(section: str) -> list[str]:
        return [f"{k} = {json.dumps(v)}" for k, v in extra.get(section, {}).items()]

    lines = [f'site = "{site}"', "[mqtt]", 'host = "127.0.0.1"', f"port = {broker_port}",
             *keys("mqtt"), "[api]", 'host = "127.0.0.1"', f"port = {api_port}", *keys("api"),
             "[store]", f'path = "{store}"', *keys("store")]
    for room in rooms:
        lines.append("[[rooms]]")
        for key, value in room.items():
            if isinstance(value, dict):
                continue
            text = str(value).lower() if isinstance(value, bool) else json.dumps(value)
            lines.append(f"{key} = {text}")
        for key, value in room.items():
            if isinstance(value, dict):
                lines.append(f"[rooms.{key}]")
                lines += [f"{k} = {json.dumps(v)}" for k, v in value.items()]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


@dataclass
class TimeBase:
    start: str
    speed: float
    anchor: str
    anchor_wall_s: float
    start_s: float

    @classmethod
    def now(cls, start: str, speed: float) -> TimeBase:
        from datetime import UTC, datetime

        wall = float(int(time.time()))
        anchor = datetime.fromtimestamp(wall, tz=UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
        start_s = datetime.fromisoformat(start.replace("Z", "+00:00")).timestamp()
        return cls(start, speed, anchor, wall, start_s)

    def args(self) -> list[str]:
        return ["--clock-start", self.start, "--speed", str(self.speed), "--clock-anchor",
                self.anchor]

    def now_s(self) -> float:
        return self.sim_s_at(time.time())

    def sim_s_at(self, wall_s: float) -> float:
        return self.start_s + self.speed * (wall_s - self.anchor_wall_s)

    def wall_s_for(self, sim_s: float) -> float:
        return self.anchor_wall_s + (sim_s - self.start_s) / self.speed


@dataclass
class PauseWatch:
    """Gaps in this process's own wall clock, read as pauses of the whole machine.

    ``tick()`` is called from a wait loop that sleeps ``expected_s``; a tick later than
    ``limit_s`` means the test process, and with it every process of the site, did not run
    (a virtual machine paused or snapshotted). ``windows_s`` holds each gap in simulated
    seconds ``(start_s, end_s)`` of ``clock``: at 2400x a 4 s pause is 2.7 h of a building
    that no real building has, so a test judges the controller outside these windows.
    """

    clock: TimeBase
    limit_s: float = 2.0
    windows_s: list[tuple[float, float]] = field(default_factory=list)
    _last_wall_s: float = field(default_factory=time.time)

    def tick(self) -> None:
        now = time.time()
        if now - self._last_wall_s > self.limit_s:
            self.windows_s.append((self.clock.sim_s_at(self._last_wall_s),
                                   self.clock.sim_s_at(now)))
            print(f"machine paused for {now - self._last_wall_s:.1f} s of wall time", flush=True)
        self._last_wall_s = now

    def excused(self, sim_s: float, after_s: float) -> bool:
        """Whether ``sim_s`` lies in a pause or in the ``after_s`` seconds that follow it."""
        return any(start <= sim_s <= end + after_s for start, end in self.windows_s)


class Process:
    """A child process of the command line, its output in a file, stopped by its pid.

    ``entry`` is what runs instead of ``python -m service.cli`` (a test wrapper script).
    """

    def __init__(self, argv: list[str], log: Path, env: dict[str, str] | None = None,
                 entry: list[str] | None = None) -> None:
        self.name = argv[0]
        self.log_path = log
        self._log = log.open("ab")
        tests = str(Path(__file__).resolve().parent)
        self.proc = subprocess.Popen(
            [sys.executable, *(entry or ["-m", "service.cli"]), *argv], cwd=REPO,
            stdout=self._log, stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), tests]),
                 **(env or {})})

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def kill9(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)
        self._log.close()

    def stop(self) -> int:
        """SIGTERM, SIGKILL after 15 s; the exit status."""
        code = stop_process(self.proc, 15.0, self.name)
        self._log.close()
        return code


class Serve(Process):
    def __init__(self, config: Path, clock: TimeBase, api_port: int, log: Path,
                 token: str | None = TOKEN, env: dict[str, str] | None = None,
                 entry: list[str] | None = None) -> None:
        extra = dict(env or {})
        if token is not None:
            extra["ICNN_MPC_API_TOKEN"] = token
        super().__init__(["serve", "--config", str(config), *clock.args()], log, extra, entry)
        self.url = f"http://127.0.0.1:{api_port}"
        self.http = httpx.Client(base_url=self.url, timeout=10.0)

    def wait_healthy(self, timeout_s: float = 30.0) -> None:
        def up() -> bool:
            if self.proc.poll() is not None:
                raise AssertionError(f"serve exited with {self.proc.returncode}:\n"
                                     f"{self.output()[-3000:]}")
            try:
                return self.http.get("/health").status_code == 200
            except httpx.HTTPError:
                return False
        wait_for(up, timeout_s, "the service's /health", every_s=0.1)

    def status(self, room: str) -> dict[str, Any]:
        body: dict[str, Any] = self.http.get("/status").json()["rooms"][room]
        return body

    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {TOKEN}"}

    def metrics(self) -> dict[str, float]:
        """The Prometheus text of /metrics as {'name{labels}': value}."""
        return parse_metrics(self.http.get("/metrics").text)

    def stop(self) -> int:
        self.http.close()
        return super().stop()

    def kill9(self) -> None:
        self.http.close()
        super().kill9()


def parse_metrics(text: str) -> dict[str, float]:
    out = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            key, _, value = line.rpartition(" ")
            out[key] = float(value)
    return out



class MemoryPublisher:
    """A room controller's publisher without a broker: keeps every valve command it publishes
    (``commands`` as JSON, ``seqs``) and the last one's bytes, as the broker would retain it."""

    def __init__(self) -> None:
        self.retained: bytes | None = None
        self.commands: list[dict[str, Any]] = []

    @property
    def seqs(self) -> list[int]:
        return [int(c["seq"]) for c in self.commands]

    def publish_command(self, topics: object, payload: bytes, expiry_s: int) -> bool:
        self.retained = payload
        self.commands.append(json.loads(payload))
        return True

    def publish_status(self, topics: object, payload: bytes) -> None:
        pass


@dataclass
class Recorder:
    """Subscribes to ``topics`` and keeps every message (topic, payload, wall time).

    With ``persistent`` its session outlives a disconnection (clean start off, an hour of session
    expiry): a broker with persistence keeps its subscriptions and queues QoS 1 messages for it
    across the broker's restart. Retained messages replayed on (re)subscription are kept apart
    (``retained``), so ``messages`` holds each delivery of a publication once.
    """

    host: str
    port: int
    topics: list[str]
    persistent: bool = False
    username: str | None = None
    password: str | None = None
    messages: list[tuple[str, bytes, float]] = field(default_factory=list)
    retained: list[tuple[str, bytes, float]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        self.client = mqtt.Client(callback_api_version=CallbackAPIVersion.VERSION2,
                                  client_id=f"recorder-{id(self)}", protocol=mqtt.MQTTv5)
        self.client.on_message = self._on_message
        if self.username is not None:
            self.client.username_pw_set(self.username, self.password)
        self.client.reconnect_delay_set(min_delay=1, max_delay=2)
        subscribed = threading.Event()
        self.client.on_connect = lambda c, *a: (
            c.subscribe([(t, 1) for t in self.topics]), subscribed.set())
        properties = None
        if self.persistent:
            properties = Properties(PacketTypes.CONNECT)  # type: ignore[no-untyped-call]
            properties.SessionExpiryInterval = 3600
        self.client.connect(self.host, self.port, clean_start=not self.persistent,
                            properties=properties)
        self.client.loop_start()
        assert subscribed.wait(10), "recorder could not connect"
        time.sleep(0.2)

    def _on_message(self, client: mqtt.Client, userdata: object, msg: mqtt.MQTTMessage) -> None:
        with self._lock:
            (self.retained if msg.retain else self.messages).append(
                (msg.topic, bytes(msg.payload), time.time()))

    def on(self, suffix: str) -> list[tuple[bytes, float]]:
        with self._lock:
            return [(p, w) for t, p, w in self.messages if t.endswith(suffix)]

    def commands(self) -> list[dict[str, Any]]:
        return [json.loads(p) for p, _ in self.on("/valve/command")]

    def commands_of(self, base: str) -> list[dict[str, Any]]:
        return [json.loads(p) for p, _ in self.on(f"{base}/valve/command")]

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


def seed_history(store: Path, room: str, end_s: float, hours: float = 25.0,
                 room_c: float = 24.5, neighbor_c: float = 24.0,
                 ambient_c: Callable[[float], float] = lambda t: 24.0,
                 solar_w_m2: Callable[[float], float] = lambda t: 0.0) -> int:
    """Grid rows of the ``hours`` before ``end_s`` in the store, as a controller that ran then
    would have left them: the MPC decides from the first cycle instead of warming up for 8 h.
    Returns the file's page count afterwards."""
    from service.store import GridRow, Store

    s = Store(store)
    last = math.floor(end_s / 1200) * 1200
    for k in range(int(hours * 3)):
        t = last - 1200 * k
        s.record_cycle(room, GridRow(int(t), room_c, neighbor_c, ambient_c(t),
                                     solar_w_m2(t - 600), 0.0), None)
    pages = int(s._query("PRAGMA page_count")[0][0])
    s.close()
    return pages
