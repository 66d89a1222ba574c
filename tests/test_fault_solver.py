"""A solver that hangs or raises, in a running ``serve`` (a test-only solver registered by a
wrapper, see fault_solver.py), and in one room controller: the time limit holds, the thermostat
decides, and the next cycle tries the MPC again."""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

import pytest

from conftest import Broker
from contract_gateway import ContractGateway
from live_site import live_site
from models.control.mpc import MPCProblem, MPCSolution
from models.control.solvers import SOLVERS
from models.timebase import BASE_PERIOD_S
from service.clock import SimClock
from service.config import RoomSettings, Settings, StoreSettings
from service.controller import MAX_ABANDONED_SOLVES, SOLVE_GRACE_S
from service.runtime import Runtime
from service.store import Store
from service.topics import Topics, forecast_payload, sensor_payload
from service_harness import seed_history, wait_for

pytestmark = pytest.mark.slow  # a real serve or many generated files: 10-60 s

SPEED = 240.0
BASE = "icnn-mpc/solverfault/r"
LIMIT_S = 1.0


def test_a_hanging_or_raising_solver_in_serve(mosquitto_broker: Broker, model_pair: list[Path],
                                              tmp_path: Path) -> None:
    faults = tmp_path / "faults.txt"
    faults.write_text("ok hang ok raise ok")
    with live_site(mosquitto_broker, tmp_path, name="solverfault", start="2021-07-05T10:10:00Z",
                   speed=SPEED, models=model_pair, bases={"r": BASE}) as site:
        clock, recorder, store = site.clock, site.recorder, site.store
        serve = site.serve(site.config(room={"solver": "fault", "solve_time_limit_s": LIMIT_S}),
                           env={"ICNN_MPC_TEST_FAULTS": str(faults)},
                           entry=[str(Path(__file__).parent / "serve_with_fault_solver.py")])
        serve.wait_healthy()

        def decisions() -> list[Any]:
            s = Store(store)
            try:
                return s.decisions("r", 0, 2**40)
            finally:
                s.close()

        def solved_cycles() -> list[Any]:
            """The cycles from the first one that reached the solver on: a cycle that runs
            before the first readings arrive (a slow start close to a grid instant) falls
            back for its signals and never calls the solver, whose faults go by call."""
            all_cycles = decisions()
            lead = 0
            while lead < len(all_cycles) and all_cycles[lead].reason.startswith("signals:"):
                lead += 1
            return all_cycles[lead:]

        wait_for(lambda: len(solved_cycles()) >= 6, 8 * BASE_PERIOD_S / SPEED + 10,
                 "six cycles")
        metrics = serve.metrics()
    assert serve.stop() == 0, serve.output()[-2000:]
    cycles = solved_cycles()[:6]
    reasons = [d.reason for d in cycles]
    limit = LIMIT_S + SOLVE_GRACE_S
    assert [d.mode for d in cycles] == ["mpc", "thermostat", "mpc", "thermostat", "mpc", "mpc"], \
        reasons
    assert reasons[1] == f"timeout: no decision within {limit:.1f} s"
    assert reasons[3] == "error: InjectedFault: injected solver failure"
    # the time limit holds: the hung cycle's command reached the broker within it
    arrived = {json.loads(p)["seq"]: wall for p, wall in recorder.on("/valve/command")}
    late_s = arrived[cycles[1].seq] - clock.wall_s_for(cycles[1].time_s)
    assert late_s < limit + 1.0, late_s
    assert all(0.0 <= d.duty <= 1.0 for d in cycles)
    assert metrics['icnn_mpc_fallbacks_total{reason="timeout",room="r"}'] == 1
    assert metrics['icnn_mpc_fallbacks_total{reason="error",room="r"}'] == 1
    assert "Traceback" not in serve.output().split("injected solver failure")[-1]


# -- one room controller: hung solves are left behind, at most two of them ---------------------

class Gate:
    """A solver that waits for ``release`` (hangs) while ``closed``, else solves."""

    def __init__(self) -> None:
        self.closed = False
        self.release = threading.Event()

    def __call__(self, problem: MPCProblem) -> MPCSolution:
        if self.closed:
            self.release.wait(30)
        return SOLVERS["clarabel"](problem)


@pytest.fixture
def gate(monkeypatch: pytest.MonkeyPatch) -> Gate:
    g = Gate()
    monkeypatch.setitem(SOLVERS, "gate", g)
    return g


def test_hung_solves_are_left_behind_and_bounded(tmp_path: Path, model_pair: list[Path],
                                                 gate: Gate) -> None:
    t0 = 1_625_479_200  # 2021-07-05T10:00:00Z
    seed_history(tmp_path / "s.sqlite", "r", t0 - BASE_PERIOD_S,
                 ambient_c=ContractGateway.ambient_c, solar_w_m2=ContractGateway.solar_w_m2)
    wall = [float(t0)]
    clock = SimClock(float(t0), 1.0, float(t0), wall_time=lambda: wall[0])
    settings = Settings(site="t", store=StoreSettings(path=tmp_path / "s.sqlite"), rooms=[
        RoomSettings(name="r", models=model_pair, solver="gate", solve_time_limit_s=0.1,
                     supply_mode="cooling")])
    runtime = Runtime.create(settings, clock, connect=False)
    room = runtime.rooms["r"]
    room.restore(t0)
    topics = Topics.for_room("t", "r")

    def cycle(k: int) -> str:
        t = t0 + k * BASE_PERIOD_S
        wall[0] = float(t)
        for name, value in (("room_temperature", 24.5), ("neighbor_temperature", 24.0),
                            ("ambient_temperature", 25.0), ("solar_irradiance", 300.0)):
            runtime.on_message(topics.sensor(name), sensor_payload(value, t - 30))
        ends = [t + BASE_PERIOD_S * j for j in range(1, 30)]
        runtime.on_message(topics.forecast_weather,
                           forecast_payload(ends, [25.0] * 29, [300.0] * 29))
        decision = room.run_cycle(t, t)
        assert decision is not None
        return decision.reason

    assert cycle(0).startswith("mpc")
    gate.closed = True
    assert cycle(1).startswith("timeout")
    gate.closed = False
    assert cycle(2).startswith("mpc")  # while the first one still hangs
    gate.closed = True
    assert all(cycle(k).startswith("timeout") for k in range(3, 3 + MAX_ABANDONED_SOLVES - 1))
    assert cycle(3 + MAX_ABANDONED_SOLVES).startswith("busy: 2 earlier solves still running")
    gate.closed = False
    gate.release.set()
    wait_for(lambda: not any(t.name == "decide-r" for t in threading.enumerate()), 5,
             "the hung solves to end")
    assert cycle(4 + MAX_ABANDONED_SOLVES).startswith("mpc")
    runtime.store.close()
