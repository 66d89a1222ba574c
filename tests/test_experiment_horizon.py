"""The experiment's MPCs on a horizon of one model.

The networks come out of the experiment's own training step (a short simulated season, few
epochs), the run out of its own task runner on a day of the Payerne record: the horizon must be
21 steps of the one 20-minute network, and the loop must be the MPC's on every cycle."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from models.timebase import parse_utc
from service.backtest import catalogue, experiment

from reference_weather import PAYERNE, reference_file

#: a day of the Payerne record inside its hottest five (22 to 26 June 2016)
DAY = "2016-06-23"


@pytest.fixture(scope="module")
def season(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Path], float]:
    """The one-model controllers' networks, trained as the experiment trains them."""
    root = tmp_path_factory.mktemp("experiment-models")
    recipe = catalogue.TrainingRecipe("cooling", "2021-06-01", 30, seed=4, epochs=3)
    needed = experiment.networks_for(["picnn-mass-7h", "armax-7h"])
    assert needed == ["picnn-mass-20", "armax-20"]
    return experiment.train_season(recipe, root, lambda _: None, needed)


def _task(controller: str, season: tuple[dict[str, Path], float], out: Path,
          days: int = 1) -> catalogue.RunTask:
    paths, capacity = season
    mpc = catalogue.MPC_CONTROLLERS.get(controller)
    models = () if mpc is None else tuple(str(paths[n]) for n in mpc.networks)
    return catalogue.RunTask(
        "payerne-hot", "perfect", controller, str(reference_file(PAYERNE)), parse_utc(DAY),
        days, models, capacity, 0, 2.0, str(out / controller),
        steps=None if mpc is None else mpc.steps)


@pytest.mark.parametrize("controller", ["picnn-mass-7h", "armax-7h"])
def test_the_one_model_mpc_plans_seven_hours_with_its_20_minute_model_alone(
        controller: str, season: tuple[dict[str, Path], float], tmp_path: Path) -> None:
    kpi = experiment.run_task(_task(controller, season, tmp_path))
    form = {"picnn-mass-7h": ("picnn", "mass"), "armax-7h": ("armax", "physics")}[controller]
    assert kpi["horizon_step_periods"] == [1] * 21
    assert {(s["step_minutes"], s["arch"], s["variant"]) for s in kpi["horizon"]} == {
        (20, *form)}
    # the MPC decided every cycle of the day from the first (the warm-up left the "mass" form's
    # 36 hours of history), without a fallback of any kind
    assert kpi["cycles"] == 72
    assert kpi["fallback_fraction"] == 0.0 and kpi["fallbacks"] == {}
    assert kpi["statuses"] == {"optimal": 72}
    rows = json.loads((tmp_path / controller / "kpi.json").read_text())
    assert rows["experiment_key"] == _task(controller, season, tmp_path).key()


def test_the_one_model_mpc_keeps_the_room_cooler_than_the_thermostat(
        season: tuple[dict[str, Path], float], tmp_path: Path) -> None:
    """On a hot day (mean ambient above 24 C) the thermostat, reacting at the band's edge,
    overshoots it; the MPC on 7 hours of its linear model pre-cools and violates less."""
    mpc = experiment.run_task(_task("armax-7h", season, tmp_path))
    thermostat = experiment.run_task(_task("thermostat", season, tmp_path))
    assert thermostat["comfort_violation_kh"] > 0.5
    assert mpc["comfort_violation_kh"] < 0.8 * thermostat["comfort_violation_kh"]
