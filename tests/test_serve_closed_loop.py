"""The live controller in closed loop: ``serve`` and ``sim-room`` as two processes on one time base,
talking only through a real mosquitto, with the real scheduler, over three simulated days."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from conftest import Broker
from models.control.comfort import ComfortBand
from models.timebase import parse_utc
from service_harness import (
    PauseWatch,
    Process,
    Recorder,
    Serve,
    TimeBase,
    free_port,
    write_config,
)

DAYS = 3
SPEED = 2400.0
WARMUP_H = 8  # history the 180-minute model's features need


def _violation_kh(times_s: np.ndarray, temps_c: np.ndarray,
                  band: ComfortBand) -> tuple[float, float]:
    lower, upper = band.bounds(times_s)
    excess = np.maximum(0.0, temps_c - upper) + np.maximum(0.0, lower - temps_c)
    dt_h = np.diff(times_s, prepend=times_s[0]) / 3600.0
    return float(np.sum(excess * dt_h)), float(excess.max(initial=0.0))


@pytest.mark.slow
def test_three_days_in_closed_loop_stay_near_the_band(
    mosquitto_broker: Broker, model_pair: list[Path], tmp_path: Path
) -> None:
    base = "icnn-mpc/closedloop/umar"
    api_port = free_port()
    config = write_config(
        tmp_path / "controller.toml", broker_port=mosquitto_broker.port, api_port=api_port,
        store=tmp_path / "store.sqlite", site="closedloop",
        rooms=[{"name": "umar", "models": [str(p) for p in model_pair], "max_heat_kwh": 0.25,
                "sensor_interval_s": 300}])
    clock = TimeBase.now("2021-07-10T00:00:00Z", SPEED)
    recorder = Recorder(mosquitto_broker.host, mosquitto_broker.port, [f"{base}/#"])
    room = Process(["sim-room", "--host", "127.0.0.1", "--port", str(mosquitto_broker.port),
                    "--base", base, "--seed", "3", *clock.args()], tmp_path / "sim-room.log")
    serve = Serve(config, clock, api_port, tmp_path / "serve.log")
    try:
        serve.wait_healthy()
        pauses = PauseWatch(clock)
        end_s = clock.start_s + (WARMUP_H * 3600 + DAYS * 86400)
        progress = clock.start_s
        while clock.now_s() < end_s:
            assert room.proc.poll() is None, room.output()[-2000:]
            assert serve.proc.poll() is None, serve.output()[-2000:]
            if clock.now_s() - progress > 86400:
                progress = clock.now_s()
                print(f"closed loop: {(progress - clock.start_s) / 86400:.1f} simulated days",
                      flush=True)
            time.sleep(0.5)
            pauses.tick()
        status = serve.status("umar")
        history = serve.http.get("/history", params={
            "room": "umar", "since": "2021-07-10T00:00:00Z",
            "until": "2021-07-14T00:00:00Z"}).json()
    finally:
        assert serve.stop() == 0, serve.output()[-3000:]
        room.stop()
        recorder.close()
    # from the first MPC cycle on: before it the controller warms up its history (the sensors'
    # first readings come a little after the clock's start, so that is not exactly WARMUP_H).
    # A pause of the machine (the site's processes all stopped) loses readings for hours of
    # simulated time, and the controller rightly warms up again after it: the cycles of a pause
    # and of the warm-up after it are left out, and at most one simulated day may be.
    recovery_s = (WARMUP_H + 2) * 3600
    excused_s = sum(end - start + recovery_s for start, end in pauses.windows_s)
    if excused_s > 86400:
        pytest.skip(f"the machine paused {len(pauses.windows_s)} times, {excused_s / 3600:.0f} h "
                    f"of simulated time with the warm-ups after them: too little left to judge")

    def judged(d: dict[str, Any]) -> bool:
        return not pauses.excused(parse_utc(d["ts"]), recovery_s)

    after_warmup_s = clock.start_s + WARMUP_H * 3600 + 3600
    first_mpc = min(parse_utc(d["ts"]) for d in history["decisions"] if d["mode"] == "mpc")
    measured_from = max(after_warmup_s, first_mpc)
    readings = [json.loads(p) for p, _ in recorder.on("/sensor/room_temperature")]
    t = np.array([parse_utc(r["ts"]) for r in readings], dtype=np.float64)
    temp = np.array([r["value"] for r in readings])
    keep = (t >= measured_from) & np.array([not pauses.excused(x, recovery_s) for x in t],
                                           dtype=bool)
    violation_kh, worst_k = _violation_kh(t[keep], temp[keep], ComfortBand())
    energy = [json.loads(p) for p, _ in recorder.on("/sensor/heat_energy")]
    cooling_kwh = -sum(e["value"] for e in energy if parse_utc(e["ts"]) >= measured_from)
    decisions = [d for d in history["decisions"] if parse_utc(d["ts"]) >= measured_from]
    mpc_share = np.mean([d["mode"] == "mpc" for d in decisions if judged(d)])
    print("non-MPC cycles:", [(d["ts"], d["reason"]) for d in decisions if d["mode"] != "mpc"])
    # the controller's first cycle: at 2400x its start-up (imports, models) is hours of simulated
    # time, more on a loaded machine, so the warm-up is judged from there, not from its start
    first_cycle = min(parse_utc(d["ts"]) for d in history["decisions"])
    print(f"first cycle {first_cycle - clock.start_s:.0f} s after the clock's start, first MPC "
          f"cycle {first_mpc - first_cycle:.0f} s after it")
    print(f"closed loop {DAYS} days at {SPEED:g}x: comfort violation {violation_kh:.2f} Kh, "
          f"worst {worst_k:.2f} K, cooling {cooling_kwh:.2f} kWh, {len(decisions)} cycles, "
          f"MPC share {mpc_share:.3f} outside {excused_s / 3600:.1f} h of pauses, "
          f"last reason {status['reason']!r}")
    # history complete within 2 h of its need, counted from the first cycle that listened
    assert first_mpc <= first_cycle + WARMUP_H * 3600 + 2 * 3600
    # a cycle every 20 minutes, none lost outside the pauses
    lost_in_pauses = sum((end - start) // 1200 + 1 for start, end in pauses.windows_s)
    assert len([d for d in history["decisions"] if parse_utc(d["ts"]) >= after_warmup_s]) >= (
        DAYS * 72 - 3 - lost_in_pauses)
    assert mpc_share > 0.95, [d["reason"] for d in decisions if d["mode"] != "mpc"][:5]
    assert cooling_kwh > 1.0  # summer: the controller did cool
    assert worst_k < 1.0 and violation_kh < 3.0 * DAYS
