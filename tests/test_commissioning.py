"""Commissioning from no model: the excitation, the gate on a population of rooms, the
lifecycle's transitions, the registry, the training job, the operator's commands and REST
routes, and a simulated site that goes from an empty store to the MPC in a backtest."""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from models.control.comfort import ComfortBand
from models.control.excitation import LEVELS, PERIODS_PER_DAY, Excitation, centred_duty
from models.errors import ConfigError
from models.icnn import armax, gate
from models.icnn.artifact import save
from models.icnn.features import BaseGrid
from models.room.plant import RoomParameters
from models.room.population import draw_rooms
from models.room.simdata import SimulatedTable, SimulationConfig, simulate
from models.timebase import BASE_PERIOD_S, format_utc, parse_utc
from models.weather.synthetic import synthetic_weather
from service.api.app import create_app
from service.cli import main
from service.clock import SimClock
from service.commissioning import grid_of
from service.config import RoomSettings, Settings, StoreSettings, TrainingSettings
from service.lifecycle import Lifecycle
from service.registry import Registry, check_version
from service.runtime import Runtime
from service.store import GridRow, Store

JAN = parse_utc("2021-01-10")
JULY = parse_utc("2021-07-05")
BAND = ComfortBand()
TOKEN = "commissioning-test-token-0123"


# -- data ------------------------------------------------------------------------------------
def _table(params: RoomParameters, start_s: int, days: float, seed: int, mode: str
           ) -> SimulatedTable:
    weather = synthetic_weather(start_s - 4 * 86400, int(days) + 6, seed=seed)
    return simulate(weather, SimulationConfig(start_s=start_s, days=days, seed=seed, mode=mode),
                    params if params.mode == mode else replace(params, mode=mode))


def _rows(table: SimulatedTable) -> list[GridRow]:
    return [GridRow(int(t), *(float(c[i]) for c in table.columns()))
            for i, t in enumerate(table.time_s)]


def _grid(table: SimulatedTable) -> BaseGrid:
    grid = grid_of(_rows(table), "test")
    assert grid is not None
    return grid


def _store(path: Path, room: str, table: SimulatedTable) -> Path:
    store = Store(path)
    for row in _rows(table):
        store.record_cycle(room, row, None)
    store.close()
    return path


# -- the excitation ----------------------------------------------------------------------------
def test_the_excitation_is_a_seeded_multilevel_signal_of_the_time() -> None:
    x = Excitation(seed=5)
    day = [x.level(JAN + k * BASE_PERIOD_S) for k in range(PERIODS_PER_DAY)]
    assert set(day) <= set(LEVELS) and len(set(day)) >= 3
    # the same seed and time give the same level (a restart continues it), another seed not
    assert day == [Excitation(seed=5).level(JAN + k * BASE_PERIOD_S)
                   for k in range(PERIODS_PER_DAY)]
    assert day != [Excitation(seed=6).level(JAN + k * BASE_PERIOD_S)
                   for k in range(PERIODS_PER_DAY)]
    # segments of 1 to 6 periods within a day
    runs, length = [], 1
    for a, b in itertools.pairwise(day):
        if a == b:
            length += 1
        else:
            runs.append(length)
            length = 1
    assert max(runs) <= 6 and min(runs) >= 1 and len(runs) >= 72 // 6
    # a level d opens the valve for the first round(20 d) minutes of its period
    for k in range(6):
        t0 = JAN + k * BASE_PERIOD_S
        open_minutes = sum(x.minute_duty(t0 + 60 * m) for m in range(20))
        assert open_minutes == round(20 * x.level(t0))
    # the valve's duty moves by the amplitude around a centre whose four duties (levels -1,
    # -1/3, 1/3, 1, equally likely) average the thermostat's mean, also near closed or open,
    # where the duties clip: the excitation delivers the thermostat's heat
    times = [JAN + k * BASE_PERIOD_S for k in range(30 * PERIODS_PER_DAY)]
    for mean in (0.0, 0.05, 0.1, 0.4, 0.5, 0.9, 0.97, 1.0):
        centre = centred_duty(mean, x.amplitude)
        four = [min(1.0, max(0.0, centre + x.amplitude * (2 * level - 1))) for level in LEVELS]
        assert float(np.mean(four)) == pytest.approx(mean, abs=1e-6)
        duties = np.array([x.duty(t, mean) for t in times])
        assert set(np.round(duties, 6)) <= set(np.round(four, 6))
        assert abs(float(np.mean(duties)) - mean) < 0.06
    # where no duty clips the mean is the centre; around 0.4 the lowest level clips at 0, so
    # the others move down (without it they would deliver 0.425)
    assert centred_duty(0.5, 0.5) == pytest.approx(0.5)
    assert centred_duty(0.5, 0.25) == pytest.approx(0.5) and centred_duty(0.4, 0.25) == 0.4
    assert centred_duty(0.4, 0.5) == pytest.approx(0.4 - 0.1 / 3)
    assert x.duty(JAN, math.nan) == pytest.approx(
        min(1.0, max(0.0, 0.5 + 0.5 * (2 * x.level(JAN) - 1))))


def test_the_excitation_acts_only_inside_the_band_with_its_margin() -> None:
    x = Excitation(seed=1, margin_k=0.5)
    noon = JAN + 12 * 3600  # 13:00 in Zurich: the day band 22..25 C
    assert x.inside(23.5, noon, BAND) and x.inside(22.5, noon, BAND)
    assert not x.inside(22.4, noon, BAND) and not x.inside(24.6, noon, BAND)
    assert not x.inside(math.nan, noon, BAND)
    # from 18:00 the night's upper bound (23 C from 22:00) is inside the look-ahead
    evening = JAN + 17 * 3600 + 1200  # 18:20 in Zurich
    assert not x.inside(23.5, evening, BAND) and x.inside(22.5, evening, BAND)
    assert Excitation(seed=1, lookahead_s=0).inside(23.5, evening, BAND)
    with pytest.raises(ValueError):
        Excitation(seed=-1)
    with pytest.raises(ValueError):
        Excitation(seed=1, min_periods=3, max_periods=2)


def test_the_excitation_waits_for_the_thermostats_own_mean(tmp_path: Path) -> None:
    """A room without a model, from its start (or a restart): the thermostat decides until
    its mean duty spans six hours of its own minutes, and the excitation then moves the valve
    around that mean (shut at 23.0 C at noon: 0), not around a guess."""
    from test_watchdog import _cycle, _start

    settings = Settings(site="t", store=StoreSettings(path=tmp_path / "s.sqlite"),
                        rooms=[RoomSettings(name="r", supply_mode="heating")])
    noon = JAN + 11 * 3600  # 12:00 in Zurich

    def period(runtime: Runtime, t_s: int) -> str:
        """The cycle at ``t_s`` (room at 23.0 C), then the period's minutes."""
        decision = _cycle(runtime, t_s, 23.0)
        room = runtime.rooms["r"]
        for k in range(BASE_PERIOD_S // 60):  # the controller's minute runs at a cycle's too
            minute_s = t_s + 60 * k
            if k:
                assert room.inputs.accept_sensor("room_temperature", 23.0, minute_s - 30,
                                                 minute_s) is None
            room.run_minute(minute_s, minute_s + 1.0)
        return decision.reason

    for restart in (False, True):
        start = noon - 19 * BASE_PERIOD_S + restart * 86400
        runtime = _start(settings, start)
        reasons = [period(runtime, start + k * BASE_PERIOD_S) for k in range(19)]
        runtime.store.close()
        assert all("mean duty is measured" in r for r in reasons[:18]), reasons[:18]
        assert "6.0 of 6 h" not in reasons[17] and "5.7 of 6 h" in reasons[17]
        assert "excitation level" in reasons[18], reasons[18]
        assert "around the thermostat's 0.00" in reasons[18], reasons[18]


# -- the gate, on a population of rooms ----------------------------------------------------------
@pytest.fixture(scope="module")
def population_grids() -> list[tuple[str, BaseGrid]]:
    """Nine days of six population rooms (seed 13: not the solver's, not the benchmarks'),
    three in heating and three in cooling, under the thermostat and the simulator's
    excitation."""
    rooms = draw_rooms(6, seed=13)
    out = []
    for i, room in enumerate(rooms):
        mode = "heating" if i % 2 == 0 and room.params.mode != "cooling" else "cooling"
        start = JAN if mode == "heating" else JULY
        out.append((f"{room.name}-{mode}", _grid(_table(room.params, start, 9, 20 + i, mode))))
    return out


def test_the_gate_accepts_each_rooms_own_model_and_rejects_the_others(
        population_grids: list[tuple[str, BaseGrid]]) -> None:
    settings = gate.GateSettings()
    own = {}
    for name, grid in population_grids:
        model, rows = armax.fit_on_grid(grid, 20, ~settings.holdout_mask(grid))
        assert rows > 350  # 7 days less the 36 hours of history the first window reads
        report = gate.judge(model, grid, settings)
        assert report.accepted, (name, report.reason)
        assert [s.horizon_h for s in report.scores] == [1, 6, 24]
        own[name] = model
    wrong = 0
    for name, grid in population_grids:
        for other, model in own.items():
            if other == name:
                continue
            report = gate.judge(model, grid, settings, current=own[name])
            assert not report.accepted, (name, other, report.reason)
            wrong += 1
    assert wrong == 30


def test_the_gates_figures_are_the_errors_of_the_rollouts(
        population_grids: list[tuple[str, BaseGrid]]) -> None:
    """Persistence's figure is the RMSE of T(t0 + h) - T(t0) over the scored starts; the
    candidate's, its own rollout's (checked against ``windows.simulate``)."""
    from models.icnn import windows

    _, grid = population_grids[0]
    settings = gate.GateSettings(max_starts=10_000)
    model, _ = armax.fit_on_grid(grid, 20, ~settings.holdout_mask(grid))
    report = gate.judge(model, grid, settings)
    first = int(np.flatnonzero(settings.holdout_mask(grid))[0])
    for score in report.scores:
        steps = score.horizon_h * 3
        samples = windows.rollout_samples(grid, 20, model.schema, steps)
        rows = np.flatnonzero(samples.start_index >= first)
        chosen = samples.subset(rows)
        end = chosen.target_c[:, -1]
        persistence = math.sqrt(float(np.mean((chosen.history_c[:, -1] - end) ** 2)))
        predicted = windows.simulate(chosen, model.predict)[:, -1]
        candidate = math.sqrt(float(np.mean((predicted - end) ** 2)))
        assert score.rollouts == rows.size
        assert score.persistence_rmse_k == pytest.approx(persistence, abs=1e-4)
        assert score.candidate_rmse_k == pytest.approx(candidate, abs=1e-4)


def test_the_gate_needs_a_six_hour_rollout() -> None:
    table = _table(RoomParameters(), JAN, 3, 2, "heating")
    grid = _grid(table)
    model, _ = armax.fit_on_grid(grid, 20, np.ones(len(grid), dtype=bool))
    report = gate.judge(model, grid, gate.GateSettings(holdout_days=0.2))
    assert not report.accepted and "no 6 h rollout" in report.reason


# -- the lifecycle -----------------------------------------------------------------------------
def test_the_lifecycle_goes_through_its_phases() -> None:
    s = Lifecycle.start(0)
    assert s.phase == "commissioning" and s.training_due_s is None
    s = s.rejected("too little data", 100, 200)
    assert s.phase == "commissioning" and s.training_due_s == 200
    s = s.accepted("20210101T000000Z-armax", 300, "accepted")
    assert s.phase == "shadow" and s.candidate == "20210101T000000Z-armax" and s.live is None
    s = s.shadowed(True).shadowed(False)
    assert (s.shadow_cycles, s.shadow_failures) == (2, 1)
    dropped = s.dropped(400, "shadow rejected", 500)
    assert dropped.phase == "commissioning" and dropped.candidate is None
    s = s.promoted(400, "shadow accepted", 1000)
    assert s.phase == "mpc" and s.live == "20210101T000000Z-armax" and s.previous is None
    s = s.accepted("20210108T000000Z-armax", 1000, "accepted")
    assert s.phase == "shadow" and s.live == "20210101T000000Z-armax"
    assert s.dropped(1100, "worse", 2000).phase == "mpc"  # the live model goes on
    s = s.promoted(1100, "better", 5000)
    assert (s.live, s.previous) == ("20210108T000000Z-armax", "20210101T000000Z-armax")
    # one watchdog trip is counted; the second within 7 days takes the model off
    once = s.tripped(2000)
    assert once.phase == "mpc" and once.trips_s == (2000,)
    twice = once.tripped(2000 + 86400)
    assert twice.phase == "shadow" and twice.candidate == "20210101T000000Z-armax"
    assert twice.previous == "20210108T000000Z-armax"
    # trips a week apart do not add up
    assert once.tripped(2000 + 8 * 86400).phase == "mpc"
    back = s.rolled_back(3000, "op", 9000)
    assert (back.live, back.previous) == ("20210101T000000Z-armax", "20210108T000000Z-armax")
    assert Lifecycle.from_dict(json.loads(json.dumps(twice.to_dict()))) == twice
    with pytest.raises(ValueError):
        Lifecycle.start(0).rolled_back(1, "op", 2)
    with pytest.raises(ValueError):
        Lifecycle.from_dict({"phase": "mpc", "since_s": 0, "reason": "x"})  # no live model
    with pytest.raises(ValueError):
        Lifecycle.from_dict({"phase": "shadow"})


# -- the registry ------------------------------------------------------------------------------
def test_the_registry_keeps_whole_versions(tmp_path: Path) -> None:
    registry = Registry(tmp_path / "models")
    table = _table(RoomParameters(), JAN, 4, 3, "heating")
    model, _ = armax.fit_on_grid(_grid(table), 20, np.ones(len(_grid(table)), dtype=bool))
    art = save(tmp_path / "m.json", model)
    report = {"accepted": True, "reason": "ok", "gate": []}
    a = registry.write("r1", "armax", JAN, {"model-20min.json": art}, report)
    b = registry.write("r1", "armax", JAN, {"model-20min.json": art}, report)
    assert (a.name, b.name) == ("20210110T000000Z-armax", "20210110T000000Z-armax-2")
    assert [v.name for v in registry.versions("r1")] == [a.name, b.name]
    assert registry.get("r1", a.name).paths[0].read_bytes() == art.read_bytes()
    assert not any(p.name.startswith(".incoming") for p in (tmp_path / "models/r1").iterdir())
    for bad in ("../x", "20210110T000000Z-armax/../../etc", "latest", ""):
        with pytest.raises(ConfigError):
            check_version(bad)
    with pytest.raises(ConfigError):
        registry.get("../r1", a.name)
    with pytest.raises(ConfigError, match="no model version"):
        registry.get("r1", "20210110T000000Z-picnn-mass")
    assert registry.versions("nobody") == []


# -- the training job --------------------------------------------------------------------------
def test_the_training_job_gates_its_candidates_and_keeps_them_all(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    table = _table(RoomParameters(), JAN, 9, 4, "heating")
    store = _store(tmp_path / "s.sqlite", "r1", table)
    registry = tmp_path / "models"
    until = format_utc(int(table.time_s[-1]))
    base = ["commission", "--store", str(store), "--room", "r1", "--registry", str(registry),
            "--until", until, "--forms", "armax"]
    assert main(base) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["chosen"] == out["candidates"][0]["version"] and out["candidates"][0]["accepted"]
    assert out["capacity_kwh"]["heating"] > 0 and "cooling" not in out["capacity_kwh"]
    chosen = Registry(registry).get("r1", out["chosen"])
    assert chosen.accepted and chosen.report["gate"][0]["scores"][1]["horizon_h"] == 6
    # a model of a room of another size, brought in by hand, is judged and recorded rejected
    other = draw_rooms(4, seed=13)[2].params
    wrong_grid = _grid(_table(other, JAN, 8, 5, "heating"))
    wrong, _ = armax.fit_on_grid(wrong_grid, 20, np.ones(len(wrong_grid), dtype=bool))
    assert main([*base, "--candidate", str(save(tmp_path / "wrong.json", wrong)),
                 "--current", out["chosen"]]) == 0
    judged = json.loads(capsys.readouterr().out)
    assert judged["chosen"] is None and not judged["candidates"][0]["accepted"]
    assert "rejected" in judged["candidates"][0]["reason"]
    assert len(Registry(registry).versions("r1")) == 2
    # too few days: nothing is trained or written
    short = format_utc(int(table.time_s[0]) + 3 * 86400)
    assert main([*base[:-4], "--until", short, "--forms", "armax"]) == 0
    refused = json.loads(capsys.readouterr().out)
    assert refused["candidates"] == [] and "fewer than the 7" in refused["notes"][0]
    assert len(Registry(registry).versions("r1")) == 2


# -- the operator ------------------------------------------------------------------------------
def _site(tmp_path: Path, table: SimulatedTable) -> tuple[Path, Settings]:
    store = _store(tmp_path / "s.sqlite", "r1", table)
    config = tmp_path / "controller.toml"
    config.write_text(f'site = "t"\n[store]\npath = "{store}"\n[[rooms]]\nname = "r1"\n'
                      'supply_mode = "heating"\n', encoding="utf-8")
    settings = Settings(site="t", store=StoreSettings(path=store),
                        rooms=[RoomSettings(name="r1", supply_mode="heating")],
                        api_token=TOKEN)  # type: ignore[arg-type]
    return config, settings


def _two_versions(tmp_path: Path, settings: Settings, table: SimulatedTable) -> tuple[str, str]:
    """An accepted version of the room's own data and a rejected one of another room."""
    until = format_utc(int(table.time_s[-1]))
    base = ["commission", "--store", str(settings.store.path), "--room", "r1", "--registry",
            str(settings.registry_path), "--until", until, "--forms", "armax"]
    assert main(base) == 0
    good = Registry(settings.registry_path).versions("r1")[-1].name
    other = draw_rooms(4, seed=13)[2].params
    wrong_grid = _grid(_table(other, JAN, 8, 5, "heating"))
    wrong, _ = armax.fit_on_grid(wrong_grid, 20, np.ones(len(wrong_grid), dtype=bool))
    assert main([*base, "--candidate", str(save(tmp_path / "wrong.json", wrong))]) == 0
    bad = Registry(settings.registry_path).versions("r1")[-1].name
    assert not Registry(settings.registry_path).get("r1", bad).accepted
    return good, bad


def test_the_models_command_lists_promotes_and_rolls_back(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    table = _table(RoomParameters(), JAN, 9, 4, "heating")
    config, settings = _site(tmp_path, table)
    good, bad = _two_versions(tmp_path, settings, table)
    capsys.readouterr()
    now = ["--config", str(config), "--now", format_utc(int(table.time_s[-1]))]
    assert main(["models", "list", "r1", *now]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert [(v["version"], v["accepted"]) for v in listed["versions"]] == [(good, True),
                                                                          (bad, False)]
    # serve has not run the room: no phase start is made up
    assert listed["since"] is None and listed["reason"].startswith("no lifecycle stored yet")
    assert main(["models", "promote", "r1", bad, *now]) == 2  # rejected by the gate
    assert "rejected by the gate" in capsys.readouterr().err
    assert main(["models", "promote", "r1", good, *now, "--actor", "alice"]) == 0
    promoted = json.loads(capsys.readouterr().out)
    assert (promoted["phase"], promoted["live"]) == ("mpc", good)
    assert main(["models", "promote", "r1", bad, *now, "--force"]) == 0
    assert json.loads(capsys.readouterr().out)["live"] == bad
    assert main(["models", "rollback", "r1", *now]) == 0
    back = json.loads(capsys.readouterr().out)
    assert (back["live"], back["previous"]) == (good, bad)
    store = Store(settings.store.path)
    events = [(e.event, e.actor) for e in store.audit("r1")][:3]
    store.close()
    assert events[-1] == ("lifecycle mpc", "alice")
    assert all(event == "lifecycle mpc" for event, _ in events)


def test_the_rest_api_lists_promotes_and_rolls_back(tmp_path: Path) -> None:
    table = _table(RoomParameters(), JAN, 9, 4, "heating")
    _, settings = _site(tmp_path, table)
    good, bad = _two_versions(tmp_path, settings, table)
    now = float(table.time_s[-1])
    runtime = Runtime.create(settings, SimClock(now, 1.0, 0.0, wall_time=lambda: 0.0),
                             connect=False)
    runtime.rooms["r1"].restore(now)
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with TestClient(create_app(runtime, manage=False)) as client:
        listed = client.get("/rooms/r1/models").json()
        assert listed["lifecycle"]["phase"] == "commissioning"
        assert [v["accepted"] for v in listed["versions"]] == [True, False]
        assert client.post(f"/rooms/r1/models/{good}/promote").status_code == 401
        assert client.post(f"/rooms/r1/models/{bad}/promote", headers=auth).status_code == 409
        assert client.post("/rooms/r1/models/..%2Fx/promote", headers=auth).status_code in (
            404, 422)
        done = client.post(f"/rooms/r1/models/{good}/promote", headers=auth)
        assert done.status_code == 200 and done.json()["lifecycle"]["live"] == good
        assert runtime.rooms["r1"].model is not None
        assert client.post("/rooms/r1/models/rollback", headers=auth).status_code == 409
        forced = client.post(f"/rooms/r1/models/{bad}/promote", headers=auth,
                             json={"force": True})
        assert forced.status_code == 200 and forced.json()["lifecycle"]["live"] == bad
        back = client.post("/rooms/r1/models/rollback", headers=auth).json()
        assert back["lifecycle"]["live"] == good
        assert [e["actor"] for e in back["audit"]][:3] == ["api:testclient"] * 3
        status = client.get("/status").json()["rooms"]["r1"]
        assert status["lifecycle"]["live"] == good and status["model_loaded"] is True
        # a reload of the configured artifacts leaves the commissioned room's version acting
        assert runtime.reload_models()["r1"].startswith("commissioned")
        assert runtime.rooms["r1"].model is not None
        assert client.get("/rooms/nobody/models").status_code == 404
    runtime.store.close()


# -- a site from an empty store, in a backtest ---------------------------------------------------
@pytest.mark.slow  # six simulated days, minute by minute
def test_a_site_commissions_itself_from_an_empty_store(tmp_path: Path) -> None:
    """The UMAR room in January with short settings (3 days of data, 1 held out, 12 hours of
    shadow, retraining every day): commissioning with the excitation visible in the recorded
    duties and inside the band with its margin whenever it acts, a training job in its own
    process, the gate, the shadow, then the MPC with the capacity measured in the site's data;
    a retrained candidate shadows while the live model acts."""
    from service.backtest.loop import BacktestSpec, run_backtest
    from service.simroom.device import WeatherSource

    room = RoomSettings(name="room", supply_mode="heating", commissioning={
        "min_days": 3, "holdout_days": 1, "shadow_hours": 12, "retrain_days": 1,
        "forms": ["armax"]})
    spec = BacktestSpec(controller="commissioned", start_s=JAN, days=6, room=room,
                        warmup_days=0.1, registry=tmp_path / "models",
                        training=TrainingSettings(timeout_s=300))
    run = run_backtest(spec, WeatherSource(None, 1), store_path=tmp_path / "s.sqlite")
    kinds = [c.kind for c in run.cycles]
    first_mpc = kinds.index("mpc")
    assert set(kinds[:first_mpc]) == {"commissioning", "shadow"}
    assert kinds.count("shadow") % 36 == 0  # twelve hours each (a first may be dropped)
    excited = [c for c in run.cycles[:first_mpc] if "excitation level" in c.reason]
    fractional = {round(c.duty, 2) for c in excited} - {0.0, 1.0}
    assert len(fractional) >= 5 and len(excited) > 60
    lower, upper = BAND.bounds(np.array([c.time_s for c in excited], dtype=np.float64))
    air = np.array([c.air_c for c in excited])
    assert np.all(air >= lower + 0.45) and np.all(air <= upper - 0.45)  # sensor noise aside
    assert (run.cycles[first_mpc].time_s - JAN) / 86400 < 5.0
    store = Store(tmp_path / "s.sqlite")
    doc = store.lifecycle("room")
    evidence = store.state_doc("room", "pulse")
    events = [e.event for e in reversed(store.audit("room"))]
    store.close()
    assert doc is not None and doc["phase"] in ("mpc", "shadow")  # a retrained one may shadow
    assert doc["live"].endswith("-armax")
    pulse = [e for e in events if e == "pulse period"]
    events = [e for e in events if e != "pulse period"]
    assert events[:2] == ["lifecycle commissioning", "lifecycle shadow"]
    assert set(events) == {"lifecycle commissioning", "lifecycle shadow", "lifecycle mpc"}
    # retraining: a candidate shadows again after the first MPC phase, while the live acts
    live_from = events.index("lifecycle mpc")
    assert "lifecycle shadow" in events[live_from:], events
    assert set(kinds[first_mpc:]) <= {"mpc", "floor"}
    live = Registry(tmp_path / "models").get("room", doc["live"])
    capacity = live.report["capacity_kwh"]["heating"]
    assert capacity == pytest.approx(0.39, abs=0.03)  # UMAR's panels, not the 0.25 default
    mpc = [c for c in run.cycles[first_mpc:] if c.kind == "mpc"]
    assert len(mpc) > 40 and max(c.duty for c in mpc) > 0.0
    # with January's warm supply UMAR's air swings about 0.6 K in a 20-minute pulse (0.3 K in
    # July): the room measures it and pulses at 600 s
    assert pulse == ["pulse period"] and evidence is not None, evidence
    assert evidence["chosen"]["period_s"] == 600, evidence["chosen"]
    assert 0.45 < evidence["chosen"]["swing_k"]["1200"] < 0.8


@pytest.mark.slow  # seven simulated days, minute by minute
def test_a_fast_room_pulses_at_the_period_its_swing_allows(tmp_path: Path) -> None:
    """A population room whose light air swings about 1 K within a 20-minute pulse: while it
    commissions, the excitation pulses at 1200, 600 and 300 s in turn, the controller chooses
    300 s from the swing it measured (stored and audited once), and the excitation's pulses
    then open the valve four times in every 20 minutes."""
    from service.backtest.loop import BacktestSpec, run_backtest
    from service.simroom.device import WeatherSource

    params = replace(draw_rooms(13, seed=29)[1].params, mode="cooling")
    room = RoomSettings(name="room", supply_mode="cooling",
                        commissioning={"min_days": 30, "holdout_days": 1,
                                       "pulse_min_samples": 3})
    spec = BacktestSpec(controller="commissioned", start_s=parse_utc("2021-07-05"), days=7,
                        room=room, params=params, warmup_days=0.1, registry=tmp_path / "m")
    run = run_backtest(spec, WeatherSource(None, 1), store_path=tmp_path / "s.sqlite")
    store = Store(tmp_path / "s.sqlite")
    evidence = store.state_doc("room", "pulse")
    chosen_at = [e.time_s for e in store.audit("room") if e.event == "pulse period"]
    store.close()
    assert evidence is not None and evidence["chosen"]["period_s"] == 300, evidence
    assert evidence["chosen"]["swing_k"]["1200"] > 0.8 and len(chosen_at) == 1
    m = run.minutes
    edges = []  # valve openings per excitation cycle with a duty that switches it
    for c in run.cycles:
        if c.time_s <= chosen_at[0] or "excitation level" not in c.reason or \
                not 0.2 <= c.duty <= 0.8:
            continue
        inside = (m.time_s > c.time_s) & (m.time_s <= c.time_s + BASE_PERIOD_S)
        # the excitation drove every minute: commanded, and the room inside its margin by day
        lower, upper = BAND.bounds(m.time_s[inside].astype(np.float64))
        room_c = m.room_c[inside]
        if not (m.commanded[inside].all() and np.all(room_c > lower + 0.5)
                and np.all(room_c < upper - 0.5)):
            continue
        open_ = m.open_fraction[inside] > 0.5
        edges.append(int(np.sum(open_[1:] & ~open_[:-1]) + open_[0]))
    assert len(edges) >= 3 and np.median(edges) == 4, edges


def test_a_failed_training_job_is_reported_by_its_last_line(tmp_path: Path) -> None:
    """A job that fails after writing megabytes to stderr: the room hears the exit status and
    the log's last line."""
    from service.trainer import TrainingJobs

    job = tmp_path / "job.sh"
    job.write_text("#!/bin/sh\nhead -c 5000000 /dev/zero | tr '\\0' x >&2\n"
                   "printf '\\nthe last words\\n' >&2\nexit 3\n", encoding="utf-8")
    job.chmod(0o755)

    class Room:
        name = "r1"
        settings = RoomSettings(name="r1")

        def __init__(self) -> None:
            self.heard: list[tuple[object, str | None]] = []

        def training_due(self, now_s: float) -> bool:
            return True

        def live_version(self) -> str | None:
            return None

        def training_finished(self, result: object, failure: str | None,
                              now_s: float) -> None:
            self.heard.append((result, failure))

    room = Room()
    jobs = TrainingJobs(TrainingSettings(timeout_s=60), tmp_path / "s.sqlite",
                        tmp_path / "models", python=str(job))
    jobs.run_blocking(room, float(JAN))
    assert room.heard == [(None, "exit status 3: the last words")]
    assert jobs.failed == 1 and jobs.running is None
