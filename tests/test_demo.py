"""``icnn-mpc demo`` as a user runs it: a subprocess that starts a broker, the simulated room and
the controller, reaches the first MPC command on the broker, and leaves no process behind when
stopped by SIGINT (Ctrl-C) or SIGTERM."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import pytest

from local_broker import have_mosquitto
from secure_broker import Session
from service.cli import main
from service.cli.demo import BASE, RECIPE, accepts, cached_models
from service_harness import REPO, Recorder, demo_model_pair, free_port, wait_for

SPEED = 2400.0  # the 8-hour warm-up in 12 s


@pytest.fixture(scope="session")
def demo_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo's output directory with its model cache (shared with tests/test_dashboard.py)."""
    out = tmp_path_factory.getbasetemp() / "demo"
    demo_model_pair(out)
    return out


@dataclass
class Demo:
    """``icnn-mpc demo`` as a child process, its output collected line by line."""

    argv: list[str]
    lines: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", *self.argv], cwd=REPO,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            env={**os.environ, "PYTHONPATH": str(REPO)})
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def output(self) -> str:
        return "\n".join(self.lines)

    def line(self, prefix: str, timeout_s: float) -> str:
        def found() -> bool:
            if self.proc.poll() is not None and not self._reader.is_alive():
                raise AssertionError(f"the demo exited with {self.proc.returncode}:\n"
                                     f"{self.output()[-3000:]}")
            return any(x.strip().startswith(prefix) for x in self.lines)
        wait_for(found, timeout_s, f"the demo's line {prefix!r}", every_s=0.1)
        return next(x.strip() for x in self.lines if x.strip().startswith(prefix))

    def stop(self, sig: signal.Signals) -> int:
        self.proc.send_signal(sig)
        try:
            rc = self.proc.wait(timeout=60)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self._reader.join(timeout=10)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        return int(rc)


def _descendants(pid: int) -> dict[int, str]:
    """Every process below ``pid`` (by parent pid in /proc), with its command line."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        parents[int(entry.name)] = int(stat[stat.rindex(")") + 2:].split()[1])
    found: dict[int, str] = {}
    frontier = [pid]
    while frontier:
        parent = frontier.pop()
        for child, ppid in parents.items():
            if ppid == parent and child not in found:
                try:
                    found[child] = (Path("/proc") / str(child) / "cmdline").read_bytes() \
                        .replace(b"\0", b" ").decode(errors="replace")
                except OSError:
                    continue
                frontier.append(child)
    return found


def _alive(pid: int, cmdline: str) -> bool:
    """Whether ``pid`` still runs the same program (a reused pid runs another)."""
    try:
        now = (Path("/proc") / str(pid) / "cmdline").read_bytes().replace(b"\0", b" ")
    except OSError:
        return False
    return now.decode(errors="replace") == cmdline


@pytest.fixture
def ports() -> Iterator[tuple[int, int]]:
    api = free_port()
    mqtt = free_port()
    while mqtt == api:
        mqtt = free_port()
    yield api, mqtt


@pytest.fixture
def demo(demo_out: Path, ports: tuple[int, int]) -> Iterator[Demo]:
    """The demo at :data:`SPEED` on the free ``ports`` (API, broker), started; the test stops
    it with the signal it tests (SIGTERM here should it not have)."""
    api_port, mqtt_port = ports
    started = Demo(["demo", "--speed", f"{SPEED:g}", "--out", str(demo_out), "--api-port",
                    str(api_port), "--mqtt-port", str(mqtt_port)])
    yield started
    if started.proc.poll() is None:
        started.stop(signal.SIGTERM)


def _children_once_up(demo: Demo) -> dict[int, str]:
    """The demo's processes once it has printed the API token (all of them started)."""
    demo.line("API token", 60)
    return _descendants(demo.proc.pid)


needs_mosquitto = pytest.mark.skipif(not have_mosquitto(),
                                     reason="the mosquitto binary is not installed")


@pytest.mark.slow
@needs_mosquitto
def test_the_demo_reaches_the_mpc_and_ctrl_c_leaves_nothing(
        demo: Demo, ports: tuple[int, int]) -> None:
    api_port, mqtt_port = ports
    recorder: Recorder | None = None
    children: dict[int, str] = {}
    conf = ""
    try:
        assert "cached" in demo.line("models", 20)
        assert demo.line("dashboard", 60) == f"dashboard  http://127.0.0.1:{api_port}/"
        token = demo.line("API token", 5).split()[2]
        assert re.fullmatch(r"[0-9a-f]{32}", token)
        # the broker takes no anonymous client; the read-only viewer's password is in a file
        broker_line = demo.line("broker", 5)
        viewer_file = Path(broker_line.rsplit(" ", 1)[1])
        assert viewer_file.stat().st_mode & 0o077 == 0
        anonymous = Session(SimpleNamespace(host="127.0.0.1", port=mqtt_port), None)
        assert anonymous.connect().is_failure
        recorder = Recorder("127.0.0.1", mqtt_port, [f"{BASE}/valve/command"],
                            username="viewer", password=viewer_file.read_text().strip())
        wait_for(lambda: any(c["mode"] == "mpc" for c in recorder.commands()), 60,
                 "the first MPC command on the broker")
        first = next(c for c in recorder.commands() if c["mode"] == "mpc")
        assert 0.0 <= first["duty"] <= 1.0 and first["period_s"] == 1200
        # the demo's day is a cooling day: the MPC has something to do
        with urllib.request.urlopen(f"http://127.0.0.1:{api_port}/status", timeout=5) as r:
            assert json.load(r)["rooms"]["umar"]["supply_mode"] == "cooling"
        children = _descendants(demo.proc.pid)
        names = {n for n in ("mosquitto", "sim-room", "serve")
                 if any(n in cmd for cmd in children.values())}
        assert names == {"mosquitto", "sim-room", "serve"}, children
        # the token travels in serve's environment, never on a command line
        assert all(token not in cmd for cmd in children.values())
        serve_pid = next(p for p, cmd in children.items() if " serve " in cmd)
        assert f"ICNN_MPC_API_TOKEN={token}".encode() in \
            (Path("/proc") / str(serve_pid) / "environ").read_bytes().split(b"\0")
        conf = next(cmd for cmd in children.values() if "mosquitto" in cmd).split()[-1]
        assert Path(conf).is_file()
        wait_for(lambda: "first MPC command" in demo.output(), 10, "the demo's own report")
    finally:
        if recorder is not None:
            recorder.close()
        rc = demo.stop(signal.SIGINT)
    assert rc == 0, demo.output()[-3000:]
    assert [p for p, cmd in children.items() if _alive(p, cmd)] == []
    assert not accepts(api_port) and not accepts(mqtt_port)
    assert not Path(conf).parent.exists()  # the temporary configuration is gone
    assert "stopped serve" in demo.output()


@pytest.mark.slow
@needs_mosquitto
def test_sigterm_stops_the_demo_as_well(demo: Demo) -> None:
    try:
        children = _children_once_up(demo)
        assert len(children) == 3, children
    finally:
        rc = demo.stop(signal.SIGTERM)
    assert rc == 0, demo.output()[-3000:]
    assert [p for p, cmd in children.items() if _alive(p, cmd)] == []


def test_the_cache_is_refused_when_it_does_not_load_or_fits_another_recipe(
        demo_out: Path, tmp_path: Path) -> None:
    cache = tmp_path / "models"
    shutil.copytree(demo_out / "models", cache)
    assert cached_models(cache) is not None
    (cache / "recipe.json").write_text(json.dumps({**RECIPE, "days": 30}), encoding="utf-8")
    assert cached_models(cache) is None
    (cache / "recipe.json").write_text(json.dumps(RECIPE), encoding="utf-8")
    artifact = cache / "picnn-mpc-180min.json"
    artifact.write_text(artifact.read_text(encoding="utf-8")[:-200], encoding="utf-8")
    assert cached_models(cache) is None


def test_bad_arguments_end_in_one_line(capsys: pytest.CaptureFixture[str],
                                       tmp_path: Path) -> None:
    assert main(["demo", "--speed", "0"]) == 2
    assert main(["demo", "--clock-start", "yesterday"]) == 2
    port = free_port()
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", port))
        busy.listen()
        assert main(["demo", "--api-port", str(port), "--out", str(tmp_path)]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 3 and all(e.startswith("icnn-mpc demo: error:") for e in errors), errors


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
@needs_mosquitto
def test_a_killed_demo_takes_its_children_along(demo: Demo) -> None:
    try:
        children = _children_once_up(demo)
        conf = next(cmd for cmd in children.values() if "mosquitto" in cmd).split()[-1]
    finally:
        demo.stop(signal.SIGKILL)  # no handler runs: the kernel ends the children
    wait_for(lambda: not any(_alive(p, cmd) for p, cmd in children.items()), 30,
             "the children of a killed demo to end")
    shutil.rmtree(Path(conf).parent, ignore_errors=True)  # what only the demo would remove
