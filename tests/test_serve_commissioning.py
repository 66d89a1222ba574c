"""A site from ``docker compose up`` with no model: ``serve`` and ``sim-room`` over a real
mosquitto on an accelerated clock, the room commissioning itself to the MPC."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import Broker
from models.control.comfort import ComfortBand
from models.icnn import armax
from models.icnn.artifact import save
from models.room.population import draw_rooms
from models.room.simdata import SimulationConfig, simulate
from models.timebase import format_utc, parse_utc
from models.weather.synthetic import synthetic_weather
from service.commissioning import grid_of
from service.store import GridRow
from service_harness import (
    REPO,
    PauseWatch,
    Process,
    Recorder,
    Serve,
    TimeBase,
    free_port,
    write_config,
)

SPEED = 2400.0
START = "2021-01-10T00:00:00Z"
BAND = ComfortBand()


def _wrong_room_model(path: Path) -> Path:
    """The linear form fitted to a week of a population room of another size (what an
    operator might bring from the wrong room)."""
    other = draw_rooms(4, seed=13)[2].params
    start = parse_utc("2021-01-10")
    weather = synthetic_weather(start - 4 * 86400, 12, seed=5)
    table = simulate(weather, SimulationConfig(start_s=start, days=7, seed=5, mode="heating"),
                     other)
    rows = [GridRow(int(t), *(float(c[i]) for c in table.columns()))
            for i, t in enumerate(table.time_s)]
    grid = grid_of(rows, "wrong room")
    assert grid is not None
    model, _ = armax.fit_on_grid(grid, 20, np.ones(len(grid), dtype=bool))
    return save(path, model)


@pytest.mark.slow
def test_a_room_without_a_model_commissions_itself_to_the_mpc(
        mosquitto_broker: Broker, tmp_path: Path) -> None:
    base = "icnn-mpc/commission/umar"
    api_port = free_port()
    store = tmp_path / "store.sqlite"
    config = write_config(
        tmp_path / "controller.toml", broker_port=mosquitto_broker.port, api_port=api_port,
        store=store, site="commission",
        rooms=[{"name": "umar", "supply_mode": "heating", "sensor_interval_s": 300,
                "commissioning": {"min_days": 2.0, "holdout_days": 1.0, "shadow_hours": 12.0,
                                  "forms": ["armax"], "excitation_seed": 4}}])
    clock = TimeBase.now(START, SPEED)
    recorder = Recorder(mosquitto_broker.host, mosquitto_broker.port, [f"{base}/#"])
    room = Process(["sim-room", "--host", "127.0.0.1", "--port", str(mosquitto_broker.port),
                    "--base", base, "--seed", "3", *clock.args()], tmp_path / "sim-room.log")
    serve = Serve(config, clock, api_port, tmp_path / "serve.log")
    mpc_since = None
    try:
        serve.wait_healthy()
        pauses = PauseWatch(clock)
        deadline = clock.start_s + 6 * 86400
        while clock.now_s() < deadline:
            assert room.proc.poll() is None, room.output()[-2000:]
            assert serve.proc.poll() is None, serve.output()[-2000:]
            lifecycle = serve.status("umar")["lifecycle"]
            if lifecycle["phase"] == "mpc" and mpc_since is None:
                mpc_since = clock.now_s()
            if mpc_since is not None and clock.now_s() > mpc_since + 12 * 3600:
                break
            time.sleep(0.5)
            pauses.tick()
        assert mpc_since is not None, serve.status("umar")
        live = serve.status("umar")["lifecycle"]["live"]
        # an operator's model of a room of another size goes through the gate and is rejected
        wrong = _wrong_room_model(tmp_path / "wrong.json")
        judged = subprocess.run(
            [sys.executable, "-m", "service.cli", "commission", "--store", str(store),
             "--room", "umar", "--registry", str(tmp_path / "models"), "--candidate",
             str(wrong), "--current", live, "--until", format_utc(clock.now_s())],
            cwd=REPO, capture_output=True, text=True, timeout=120)
        assert judged.returncode == 0, judged.stderr[-2000:]
        verdict = json.loads(judged.stdout)
        assert verdict["chosen"] is None and not verdict["candidates"][0]["accepted"]
        bad = verdict["candidates"][0]["version"]
        refused = serve.http.post(f"/rooms/umar/models/{bad}/promote", headers=serve.auth())
        assert refused.status_code == 409, refused.text
        time.sleep(2.0)
        status = serve.status("umar")
        history = serve.http.get("/history", params={
            "room": "umar", "since": START, "until": format_utc(clock.now_s())}).json()
        models = serve.http.get("/rooms/umar/models").json()
        metrics = serve.metrics()
    finally:
        assert serve.stop() == 0, serve.output()[-3000:]
        room.stop()
        recorder.close()
    log = serve.output()
    assert "training job started (pid" in log
    assert metrics['icnn_mpc_lifecycle_phase{phase="mpc",room="umar"}'] == 1.0
    assert metrics['icnn_mpc_lifecycle_phase{phase="commissioning",room="umar"}'] == 0.0
    assert metrics.get('icnn_mpc_training_jobs_total{outcome="accepted",room="umar"}', 0) >= 1
    assert status["lifecycle"]["live"] == live and status["mode"] == "mpc", status["reason"]
    events = [e["event"] for e in reversed(models["audit"])]
    assert events[0] == "lifecycle commissioning" and events[-1] == "lifecycle mpc"
    assert "lifecycle shadow" in events
    assert {v["version"]: v["accepted"] for v in models["versions"]}[bad] is False
    decisions = history["decisions"]
    kinds = [d["kind"] for d in decisions]
    first_mpc = kinds.index("mpc")
    assert {"commissioning", "shadow"} <= set(kinds[:first_mpc])
    # the excitation is visible in the recorded duties, and acts only inside the band
    excited = [d for d in decisions[:first_mpc] if "excitation level" in d["reason"]]
    assert len({round(d["duty"], 2) for d in excited} - {0.0, 1.0}) >= 5, [
        d["reason"] for d in decisions[:5]]
    readings = {parse_utc(json.loads(p)["ts"]): json.loads(p)["value"]
                for p, _ in recorder.on("/sensor/room_temperature")}
    times = np.array(sorted(readings), dtype=np.float64)
    temps = np.array([readings[t] for t in sorted(readings)])
    lower, upper = BAND.bounds(times)
    excess = np.maximum(0.0, temps - upper) + np.maximum(0.0, lower - temps)
    first_mpc_s = parse_utc(decisions[first_mpc]["ts"])
    # each reading of the commissioning weeks is laid to what decided the last cycle before it
    # or in the hour before that (the panels' stored heat outlives a cycle): the excitation
    # leaves the room no further outside the band than the thermostat's own overshoot does
    cycles = [(parse_utc(d["ts"]), "excitation level" in d["reason"])
              for d in decisions[:first_mpc]]
    by_excitation, by_thermostat = [0.0], [0.0]
    for t, e in zip(times, excess, strict=True):
        if not clock.start_s + 6 * 3600 < t < first_mpc_s:
            continue
        recent = [excited for ts, excited in cycles if t - 3600 - 1200 < ts <= t]
        (by_excitation if any(recent) else by_thermostat).append(float(e))
    print(f"outside the band in commissioning: at most {max(by_excitation):.2f} K after the "
          f"excitation acted, {max(by_thermostat):.2f} K under the thermostat alone")
    assert max(by_excitation) <= max(max(by_thermostat), 0.1) + 0.05
    # MPC commands reached the device after the shadow
    commands = [json.loads(p) for p, _ in recorder.on("/valve/command")]
    assert any(c["mode"] == "mpc" and parse_utc(c["ts"]) >= first_mpc_s for c in commands)
    # the excitation's commands: the thermostat's mode and renewal, the pulse periods it
    # measures in turn (the thermostat's own are minute commands)
    excitation = [c for c in commands if c["mode"] == "thermostat" and c["period_s"] > 60]
    assert len({round(c["duty"], 2) for c in excitation} - {0.0, 1.0}) >= 5
    assert {c["period_s"] for c in excitation} == {1200, 600, 300}
    # the period chosen from the measured swing is the MPC's
    chosen = status["lifecycle"]
    assert chosen["pulse"].startswith("pulses of "), chosen["pulse"]
    assert {c["period_s"] for c in commands if c["mode"] == "mpc"} == {chosen["pulse_period_s"]}
    assert all(parse_utc(c["valid_until"]) - parse_utc(c["ts"]) == 120 for c in excitation)
    assert (first_mpc_s - clock.start_s) / 86400 < 5.0
    print(f"commissioned: MPC from {format_utc(first_mpc_s)}, live {live}, "
          f"{len(excited)} excited cycles, pauses {pauses.windows_s}")
