"""The backtest: serve's cycle code against the simulated room in one process.

Short runs of every controller check the closed-loop figures against an independent computation,
that every command the gateway executed came out of RoomController, that the oracle is the bound
(never worse in cost than the learned MPC's plan on the room's true dynamics, state by state),
and that kpi.json carries the closed-loop figures' keys."""

from __future__ import annotations

import csv
import json
import math
import statistics
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from models.control.comfort import ComfortBand
from models.control.mpc import MPCSettings
from models.control.oracle import Exogenous, OracleProblem, solve_oracle
from models.errors import ConfigError
from models.timebase import parse_utc
from models.weather.series import WeatherSeries
from service.backtest import experiment
from service.backtest.gateway import MemoryGateway
from service.backtest.kpi import KPI_KEYS, closed_loop_figures, read_minutes, write_outputs
from service.backtest.loop import BacktestRun, BacktestSpec, room_state_of, run_backtest
from service.cli import main
from service.config import RoomSettings
from service.controller import RoomController
from service.runtime import load_room_model
from service.simroom.device import WeatherSource
from service.store import Store
from service.topics import Topics, valve_command_payload

START = "2021-07-10"
DAYS = 1.0


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """A 20- and a 180-minute picnn-mpc, trained briefly on simulated summer days."""
    out = tmp_path_factory.mktemp("backtest-models")
    data = out / "data.csv"
    assert main(["simulate-data", "--out", str(data), "--start", "2021-05-15", "--days", "40",
                 "--seed", "4", "--mode", "cooling"]) == 0
    paths = []
    for minutes in (20, 180):
        path = out / f"m{minutes}.json"
        assert main(["train", "--data", str(data), "--arch", "picnn", "--variant", "mpc",
                     "--step-minutes", str(minutes), "--epochs", "4", "--out", str(path)]) == 0
        paths.append(path)
    return paths


def _spec(controller: str, models: list[Path], **kw: Any) -> tuple[BacktestSpec, Any]:
    room = RoomSettings(name="room", models=models if controller == "mpc" else [],
                        max_heat_kwh=0.2)
    spec = BacktestSpec(controller, parse_utc(START), DAYS, room, **kw)  # type: ignore[arg-type]
    return spec, load_room_model(room) if controller == "mpc" else None


@pytest.fixture(scope="module")
def runs(models: list[Path]) -> dict[str, BacktestRun]:
    out = {}
    for controller in ("mpc", "thermostat", "thermostat-fixed", "oracle"):
        spec, model = _spec(controller, models, warmup_days=1.5)
        out[controller] = run_backtest(spec, WeatherSource(None, 0), model)
    return out


def _independent_figures(run: BacktestRun, minutes_csv: Path, cycles_csv: Path) -> dict[str, Any]:
    """The closed-loop figures from the written tables, by plain loops over their rows."""
    band = ComfortBand()
    violation = worst = cooling = heating = 0.0
    with minutes_csv.open() as handle:
        for row in csv.DictReader(handle):
            t = int(row["time_s"])
            lower, upper = (float(x) for x in band.bounds(t))
            temp = float(row["room_c"])
            excess = max(0.0, temp - upper) + max(0.0, lower - temp)
            violation += excess / 60.0  # every minute-end sample stands for its minute
            worst = max(worst, excess)
            heat = float(row["heat_kwh"])
            cooling += -heat if heat < 0 else 0.0
            heating += heat if heat > 0 else 0.0
    with cycles_csv.open() as handle:
        rows = list(csv.DictReader(handle))
    solves = sorted(float(r["solve_ms"]) for r in rows if r["solve_ms"])
    fallback = sum(r["mode"] != "mpc" for r in rows) / len(rows)
    return {"comfort_violation_kh": violation, "max_violation_k": worst,
            "cooling_energy_kwh": cooling, "heating_energy_kwh": heating,
            "fallback_fraction": fallback, "solves": solves}


@pytest.mark.parametrize("controller", ["mpc", "thermostat", "oracle"])
def test_the_figures_match_an_independent_computation(runs: dict[str, BacktestRun],
                                                      controller: str, tmp_path: Path) -> None:
    run = runs[controller]
    kpi = write_outputs(run, tmp_path)
    mine = _independent_figures(run, tmp_path / "minutes.csv", tmp_path / "cycles.csv")
    for key in ("comfort_violation_kh", "max_violation_k", "cooling_energy_kwh",
                "heating_energy_kwh", "fallback_fraction"):
        assert kpi[key] == pytest.approx(mine[key], abs=1e-4), key
    # the energy metered minute by minute is the room's own energy ledger
    assert kpi["energy_check"]["metered_net_kwh"] == pytest.approx(
        kpi["energy_check"]["room_ledger_net_kwh"], abs=1e-9)
    assert kpi["cooling_energy_kwh"] == pytest.approx(-run.ledger_panel_kwh, abs=1e-4)
    solves = mine["solves"]
    if controller == "thermostat":
        assert solves == [] and kpi["solve_time_ms"] == {"p50": None, "p95": None, "max": None}
        assert kpi["fallback_fraction"] == 1.0
    else:
        q = statistics.quantiles(solves, n=20, method="inclusive")  # numpy's linear rule
        assert kpi["solve_time_ms"]["p95"] == pytest.approx(q[18], abs=1e-3)
        assert kpi["solve_time_ms"]["p50"] == pytest.approx(statistics.median(solves), abs=1e-3)
        assert kpi["solve_time_ms"]["max"] == pytest.approx(solves[-1], abs=1e-3)
        assert kpi["fallback_fraction"] == 0.0, kpi["fallbacks"]
    assert kpi["cycles"] == 72 and kpi["rejected_inputs"] == 0
    assert len(run.minutes) == 1440
    assert kpi["cooling_energy_kwh"] > 0.5  # a summer day: the room was cooled


def test_kpi_json_carries_the_closed_loop_figures_keys(runs: dict[str, BacktestRun],
                                                tmp_path: Path) -> None:
    assert KPI_KEYS == ("comfort_violation_kh", "max_violation_k", "cooling_energy_kwh",
                        "heating_energy_kwh", "solve_time_ms", "fallback_fraction")
    write_outputs(runs["mpc"], tmp_path)
    document = json.loads((tmp_path / "kpi.json").read_text())
    assert list(document)[: len(KPI_KEYS)] == list(KPI_KEYS)
    assert set(document["solve_time_ms"]) == {"p50", "p95", "max"}
    for key in KPI_KEYS:
        value = document[key]
        values = value.values() if isinstance(value, dict) else [value]
        assert all(isinstance(v, float | int) and math.isfinite(v) for v in values), key
    minutes = read_minutes(tmp_path / "minutes.csv")
    np.testing.assert_allclose(minutes.room_c, runs["mpc"].minutes.room_c, rtol=1e-9)


def test_every_command_comes_out_of_the_room_controller(models: list[Path],
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    published: list[tuple[int, int, float, str]] = []
    cycles: list[int] = []
    original_publish = RoomController._publish
    original_cycle = RoomController.run_cycle

    def publish(self: RoomController, duty: float, mode: str, period_s: int,
                now_s: float) -> Any:
        command = original_publish(self, duty, mode, period_s, now_s)
        published.append((command.time_s, command.seq, command.duty, command.mode))
        return command

    def run_cycle(self: RoomController, t0_s: int, now_s: float) -> Any:
        cycles.append(t0_s)
        return original_cycle(self, t0_s, now_s)

    monkeypatch.setattr(RoomController, "_publish", publish)
    monkeypatch.setattr(RoomController, "run_cycle", run_cycle)
    accepted: list[tuple[int, int, float, str]] = []
    original_accept = MemoryGateway.publish_command

    def gateway(self: MemoryGateway, topics: Topics, payload: bytes, expiry_s: int) -> bool:
        before = self.counters.accepted
        queued = original_accept(self, topics, payload, expiry_s)
        if self.counters.accepted > before and self.held is not None:
            accepted.append((int(self.held.ts_s), self.held.seq, self.held.command.duty,
                             self.held.mode))
        return queued

    monkeypatch.setattr(MemoryGateway, "publish_command", gateway)
    for controller in ("mpc", "thermostat"):
        published.clear()
        accepted.clear()
        cycles.clear()
        spec, model = _spec(controller, models, warmup_days=1.0)
        run = run_backtest(BacktestSpec(spec.controller, spec.start_s, 0.25, spec.room),
                           WeatherSource(None, 0), model)
        assert cycles == [c.time_s for c in run.cycles] and len(cycles) == 18
        assert published and accepted == published  # nothing else reached the valve
        assert {m for *_, m in published} == ({"mpc"} if controller == "mpc" else
                                              {"thermostat"})
        assert run.minutes.commanded.all()  # the gateway's own thermostat never had to act


def test_the_fixed_setpoint_thermostat_is_the_gateway_alone_on_one_setpoint(
        runs: dict[str, BacktestRun]) -> None:
    """The typical site's baseline: no controller and no command; the gateway's thermostat
    holds 22.5 C +- 0.25 K all day, inside every hour's band, and so cools more than the
    band-following thermostat, which lets the room rise towards 25 C by day."""
    fixed, band_following = runs["thermostat-fixed"], runs["thermostat"]
    assert fixed.cycles == ()
    assert not np.any(fixed.minutes.commanded)
    room_c = np.asarray(fixed.minutes.room_c)
    assert room_c.max() < 23.0 and room_c.min() > 22.0
    kpi, base = closed_loop_figures(fixed), closed_loop_figures(band_following)
    assert kpi["comfort_violation_kh"] == 0.0
    assert kpi["cooling_energy_kwh"] > 1.2 * base["cooling_energy_kwh"] > 0.0


def test_the_oracle_is_never_worse_than_the_learned_mpc(runs: dict[str, BacktestRun]) -> None:
    """State by state along the MPC's run: the oracle's optimum against the MPC's plan, both
    judged on the room's true dynamics (the plan within the valve's capacity)."""
    run = runs["mpc"]
    spec = run.spec
    settings = MPCSettings(max_heat_kwh=spec.room.max_heat_kwh)
    weather = WeatherSource(None, 0)
    band = spec.room.comfort_band(spec.timezone)

    def sample(t: int) -> tuple[float, float]:
        s = weather.sample(t)
        return s.ambient_temperature_c, s.solar_irradiance_w_m2

    compared = 0
    for cycle in run.cycles[::2]:
        if not cycle.u_kwh:
            continue
        minutes = 20 * sum(run.step_periods)
        exogenous = Exogenous.from_functions(spec.params, cycle.time_s, minutes, sample)
        problem = OracleProblem.build(spec.params, room_state_of(cycle), cycle.supply,  # type: ignore[arg-type]
                                      band, settings, exogenous, run.step_periods)
        oracle = solve_oracle(problem)
        plan_cost = problem.evaluate(problem.within_capacity(np.array(cycle.u_kwh)))[2]
        assert oracle.cost <= plan_cost + 1e-6 * max(1.0, plan_cost), cycle.time_s
        compared += 1
    assert compared >= 30


def test_events_are_the_same_for_every_controller(models: list[Path]) -> None:
    lost = {}
    for controller in ("thermostat", "oracle"):
        spec, model = _spec(controller, models, events=True, seed=7, warmup_days=1.0)
        run = run_backtest(BacktestSpec(spec.controller, spec.start_s, 2.0, spec.room,
                                        events=True, seed=7, warmup_days=1.0),
                           WeatherSource(None, 0), model)
        m = run.minutes
        assert not (m.commanded & m.connection_lost).any()  # no command acts on a lost valve
        lost[controller] = (m.connection_lost.copy(), m.blinds_open.copy())
        kpi = closed_loop_figures(run)
        assert kpi["gateway"]["connection_lost_minutes"] > 0
    np.testing.assert_array_equal(lost["thermostat"][0], lost["oracle"][0])
    np.testing.assert_array_equal(lost["thermostat"][1], lost["oracle"][1])


def test_the_gateway_follows_the_contracts_command_rule() -> None:
    now = [1000.0 * 1200]
    gateway = MemoryGateway(lambda: now[0])
    topics = Topics("a/b")
    t = int(now[0])
    gateway.publish_command(topics, valve_command_payload(0.5, 1200, "mpc", 5, t, t + 2400), 2400)
    assert gateway.open_fraction(t, t + 60) == 1.0 and gateway.counters.accepted == 1
    assert gateway.open_fraction(t + 600, t + 660) == 0.0  # open the first 600 s of the period
    gateway.publish_command(topics, valve_command_payload(0.9, 1200, "mpc", 4, t, t + 2400), 2400)
    gateway.publish_command(topics, valve_command_payload(0.9, 1200, "mpc", 9, t - 10, t + 99),
                            2400)
    assert gateway.counters.stale == 2 and gateway.held is not None
    assert gateway.held.seq == 5
    gateway.publish_command(topics, valve_command_payload(0.9, 1200, "mpc", 6, t + 999, t + 2000),
                            2400)
    assert gateway.counters.rejected == 1  # stamped in the future
    gateway.publish_command(topics, b'{"duty": NaN}', 2400)
    assert gateway.counters.rejected == 2
    gateway.publish_command(topics, valve_command_payload(0.2, 60, "thermostat", 7, t, t + 120),
                            60)  # the broker's expiry ends it before valid_until
    assert gateway.command_at(t + 59) is not None and gateway.command_at(t + 60) is None


@pytest.mark.parametrize(("change", "message"), [
    ({"start_s": parse_utc(START) + 600}, "20-minute grid"),
    ({"days": 0.01}, "whole number"),
    ({"oracle_pwm_period_s": 90}, "pulse-width period"),
    ({"forecast": "clairvoyant"}, "forecast"),
])
def test_a_wrong_spec_is_refused_naming_the_setting(change: dict[str, Any], message: str) -> None:
    fields: dict[str, Any] = {"controller": "oracle", "start_s": parse_utc(START), "days": 1.0}
    with pytest.raises(ConfigError, match=message):
        BacktestSpec(**{**fields, **change})


def test_the_hottest_and_coldest_days_are_found() -> None:
    days = 20
    t = np.arange(days * 24, dtype=np.int64) * 3600 + 86400 * 18000
    temps = 15.0 + np.zeros(t.size)
    temps[24 * 9 : 24 * 12] = 30.0  # a heat wave on days 9 to 11
    temps[24 * 2 : 24 * 4] = -5.0  # frost on days 2 and 3, too early for the margin
    series = WeatherSeries(t, temps, np.zeros(t.size), 3600)
    start, mean = experiment.extreme_window(series, 3, hottest=True, before_days=2, after_days=2)
    assert (start - t[0]) // 86400 == 9 and mean == pytest.approx(30.0)
    start, mean = experiment.extreme_window(series, 2, hottest=False, before_days=3,
                                            after_days=1)
    assert (start - t[0]) // 86400 == 3 and mean == pytest.approx(5.0)


def test_the_experiment_says_which_weather_files_are_missing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status = main(["experiment", "--out", str(tmp_path / "out"), "--weather-dir",
                   str(tmp_path / "nowhere")])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1
    assert "payerne_bsrn_2016-06_1min.csv" in err[0] and "--weather-dir" in err[0]


def test_backtest_command_writes_kpi_and_figure(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "bt"
    assert main(["backtest", "--controller", "thermostat", "--start", START, "--days", "0.5",
                 "--warmup-days", "1", "--out", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert list(printed) == list(KPI_KEYS)
    assert (out / "run.png").stat().st_size > 10000
    assert json.loads((out / "kpi.json").read_text())["cycles"] == 36
    assert main(["backtest", "--controller", "mpc", "--start", START, "--days", "1",
                 "--out", str(out)]) == 2
    # a room that commissions itself, its store kept beside the figures
    assert main(["backtest", "--controller", "commissioned", "--start", START, "--days", "0.5",
                 "--warmup-days", "0.1", "--forms", "armax", "--out", str(out / "c")]) == 0
    capsys.readouterr()
    store = Store(out / "c" / "store.sqlite")
    doc, decisions = store.lifecycle("room"), store.decisions("room", 0, 2**40)
    store.close()
    assert doc is not None and doc["phase"] == "commissioning"
    assert any("excitation level" in d.reason for d in decisions)
    assert main(["backtest", "--controller", "thermostat", "--start", START, "--days", "1",
                 "--forms", "armax", "--out", str(out)]) == 2


def test_the_oracle_plans_with_the_mpcs_margin() -> None:
    """The oracle solves the MPC's problem with the true room: the same planning margin inside
    the band. Judged on the band itself, the margin buys comfort with energy."""
    figures = {}
    for margin_k in (0.0, 0.4):
        room = RoomSettings(name="room", max_heat_kwh=0.2, planning_margin_k=margin_k)
        spec = BacktestSpec("oracle", parse_utc(START), 1.0, room, warmup_days=1.0)
        kpi = closed_loop_figures(run_backtest(spec, WeatherSource(None, 0), None))
        figures[margin_k] = (kpi["upper_violation_kh"], kpi["cooling_energy_kwh"])
    (violation_0, energy_0), (violation_m, energy_m) = figures[0.0], figures[0.4]
    print("oracle without and with a 0.4 K margin:", figures)
    assert violation_0 > 0.01  # a day on which the upper bound binds
    assert violation_m < 0.5 * violation_0 and energy_m > energy_0
