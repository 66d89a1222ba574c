"""Offset-free planning: the estimator, the exactness of the shifted problem, and the decision
that plans with it."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from models.control.comfort import ComfortBand
from models.control.decision import DecisionSettings, RoomModel, decide, one_step_prediction
from models.control.mpc import MPCProblem, MPCSettings, SolveStatus
from models.control.offset import OffsetCorrection, OneStepPrediction, shift_band
from models.control.solvers import solve
from models.errors import ConfigError
from models.icnn.rollout import Horizon
from models.room.thermostat import Thermostat
from models.timebase import BASE_PERIOD_S
from test_decision import SETTINGS, _free_floating, _snapshot
from test_mpc import COOLING, EXACT, HEATING, check_plan, grid_search, small_problem

from mpc_cases import horizon

NOW_S = 1_700_000_400  # on the 20-minute grid


def _predictions(errors_k: list[float], now_s: int = NOW_S
                 ) -> tuple[list[OneStepPrediction], dict[int, float]]:
    """Predictions for the instants before ``now_s`` (the last at it) that the measurement
    exceeds by ``errors_k``, oldest first."""
    times = [now_s - BASE_PERIOD_S * (len(errors_k) - 1 - i) for i in range(len(errors_k))]
    measured = {t: 24.0 + 0.1 * i for i, t in enumerate(times)}
    predictions = [OneStepPrediction(t, measured[t] - e)
                   for t, e in zip(times, errors_k, strict=True)]
    return predictions, measured


def test_the_disturbance_is_the_mean_error_of_the_window() -> None:
    corr = OffsetCorrection(window_s=3 * 3600, min_samples=3)
    predictions, measured = _predictions([0.9, 0.9, 0.9] + [0.3, 0.5, 0.4] * 3)
    d, n = corr.disturbance_k(NOW_S, predictions, measured)
    assert n == 9 and d == pytest.approx(0.4)  # the three oldest lie 3 h or more back
    # a missing measurement or a non-finite prediction is no sample
    measured[NOW_S] = math.nan
    predictions[-2] = OneStepPrediction(predictions[-2].time_s, math.nan)
    assert corr.disturbance_k(NOW_S, predictions, measured)[1] == 7
    # too few samples: no offset
    few, seen = _predictions([0.5, 0.5])
    assert corr.disturbance_k(NOW_S, few, seen) == (0.0, 2)
    # a prediction for an instant after now is not measured yet, whatever the table says
    later, seen = _predictions([0.5] * 4, NOW_S + BASE_PERIOD_S)
    assert corr.disturbance_k(NOW_S, later, seen) == (pytest.approx(0.5), 3)


def test_the_disturbance_and_every_offset_are_clamped() -> None:
    corr = OffsetCorrection(max_abs_k=1.0, form="integrating")
    predictions, measured = _predictions([-4.0] * 6)
    d, _ = corr.disturbance_k(NOW_S, predictions, measured)
    assert d == -1.0
    offsets = corr.per_step_k(0.3, np.array([1200, 2400, 3600, 14400, 25200]))
    np.testing.assert_allclose(offsets, [0.3, 0.6, 0.9, 1.0, 1.0])
    constant = OffsetCorrection("constant").per_step_k(0.3, np.array([1200, 25200]))
    np.testing.assert_array_equal(constant, [0.3, 0.3])


@pytest.mark.parametrize("bad", [
    {"form": "kalman"}, {"window_s": 60}, {"min_samples": 0}, {"max_abs_k": math.inf},
    {"max_abs_k": 0.0},
])
def test_settings_out_of_range_are_refused(bad: dict[str, object]) -> None:
    with pytest.raises(ConfigError):
        OffsetCorrection(**bad)  # type: ignore[arg-type]


@pytest.mark.slow  # a dense grid of rollouts per case
@pytest.mark.parametrize(("settings", "bounds", "offset_k"), [
    (COOLING, {"upper_fraction": 0.5, "lower_fraction": None}, [0.3, 0.3]),
    (COOLING, {"upper_fraction": 0.6, "lower_fraction": 0.2}, [-0.2, -0.4]),
    (HEATING, {"upper_fraction": None, "lower_fraction": 0.5}, [0.15, 0.3]),
    (HEATING, {"upper_fraction": None, "lower_fraction": 0.5}, [-0.25, -0.25]),
])
def test_the_shifted_problem_is_solved_exactly(settings: MPCSettings, bounds: dict[str, float],
                                               offset_k: list[float]) -> None:
    """The rollout plus a constant per step is still convex and monotone: the exact solvers
    prove the optimum of the shifted problem, and a dense grid finds none better."""
    for seed in range(2):
        problem, _, _ = small_problem("picnn", settings, seed, 2, **bounds)
        lower, upper = shift_band(problem.lower_c, problem.upper_c, np.array(offset_k))
        shifted = MPCProblem(problem.horizon, problem.window, lower, upper, problem.settings)
        best, tolerance, _ = grid_search(shifted, 301)
        scale = 1e-9 * max(1.0, abs(best))
        for solver in EXACT:
            sol = solve(shifted, solver)
            check_plan(shifted, sol)
            assert sol.status == SolveStatus.OPTIMAL, sol.message
            assert abs(best - sol.cost) <= tolerance + scale and sol.cost <= best + scale
            # the slack it pays is the corrected prediction's distance from the band itself
            corrected = sol.room_temperature_c + np.array(offset_k)
            np.testing.assert_allclose(sol.slack_k, problem.minimal_slack(corrected), atol=1e-12)


@pytest.fixture(scope="module")
def hz() -> Horizon:
    return horizon("picnn", np.random.default_rng(3))


def test_a_room_warmer_than_the_model_says_is_cooled_more(hz: Horizon) -> None:
    """The model was 0.4 K too cool at every recent step: with the correction the plan
    predicts the room 0.4 K warmer, against the occupants' band, and cools at least as hard."""
    history, forecast, free = _free_floating(hz)
    upper = float(free.max()) - 0.1  # the free-floating room would pass it by 0.1 K
    band = ComfortBand(lower_c=upper - 5.0, upper_day_c=upper, upper_night_c=upper)
    times = history.time_s[-9:].tolist()
    measured = history.room_temperature_c[-9:].tolist()
    predictions = tuple(OneStepPrediction(t, m - 0.4)
                        for t, m in zip(times, measured, strict=True))
    snapshot = _snapshot(history, forecast, one_step_predictions=predictions)
    plans = {}
    for name, offset in (("off", None), ("constant", OffsetCorrection("constant"))):
        settings = DecisionSettings(band, SETTINGS.mpc, offset=offset)
        decision = decide(snapshot, RoomModel(hz), settings, Thermostat(band))
        assert decision.mode == "mpc" and decision.plan is not None, decision.reason
        plans[name] = decision
    off, on = plans["off"].plan, plans["constant"].plan
    assert off is not None and on is not None
    assert off.offset_k == () and on.offset_k == pytest.approx((0.4,) * hz.n_steps)
    assert on.upper_c == pytest.approx(off.upper_c)  # the band shown is the one planned against
    assert sum(on.u_kwh) < sum(off.u_kwh) - 1e-6  # more cooling (negative heat)
    assert plans["constant"].duty >= plans["off"].duty
    assert "offset +0.40 K of 9 errors" in plans["constant"].reason
    # the plan's own one-step prediction comes back without the offset
    prediction = one_step_prediction(on)
    assert prediction is not None
    assert prediction.room_temperature_c == pytest.approx(on.room_temperature_c[0] - 0.4)
    assert prediction.time_s == history.end_s + BASE_PERIOD_S


def test_the_controller_measures_its_errors_and_keeps_them_across_a_restart(
        tmp_path: Path) -> None:
    """A controller with the correction on: each MPC cycle's plan is judged at the next one, the
    offset is the mean of those errors, and a restart finds the same errors in the store."""
    from service.clock import SimClock
    from service.config import RoomSettings, Settings, StoreSettings
    from service.inputs import REQUIRED_SENSORS
    from service.runtime import Runtime

    from mpc_cases import random_pair_files

    room = RoomSettings(name="r", models=random_pair_files(tmp_path), supply_mode="heating",
                        safety_floor=False, comfort_watchdog_kh=0.0,
                        offset_correction="constant")
    settings = Settings(site="t", store=StoreSettings(path=tmp_path / "s.sqlite"), rooms=[room])

    def start(now_s: int) -> Runtime:
        runtime = Runtime.create(settings, SimClock(now_s, 1.0, 0.0, wall_time=lambda: 0.0),
                                 connect=False)
        runtime.rooms["r"].restore(now_s)
        return runtime

    def cycle(runtime: Runtime, t0: int) -> str:
        values = {"room_temperature": 23.0, "neighbor_temperature": 22.0,
                  "ambient_temperature": 0.0, "solar_irradiance": 0.0}
        controller = runtime.rooms["r"]
        for name in REQUIRED_SENSORS:
            assert controller.inputs.accept_sensor(name, values[name], t0 - 30, t0) is None
        decision = controller.run_cycle(t0, t0 + 1.0)
        assert decision is not None
        return decision.reason

    p = BASE_PERIOD_S
    t = 1_610_366_400 - 40 * p
    runtime = start(t)
    reasons = [cycle(runtime, t + k * p) for k in range(34)]
    mpc = [r for r in reasons if r.startswith("mpc:")]
    assert len(mpc) >= 8, reasons
    # the first MPC cycle has no error yet, the next ones one more each until the window's 9
    assert "of 0 errors" in mpc[0] and "of 1 errors" in mpc[1] and "of 9 errors" in mpc[-1]
    assert "offset +0.00 K" in mpc[1] and "offset +0.00 K" in mpc[2]  # fewer than 3: none
    assert all("offset +0.00 K" not in r and "offset -0.00 K" not in r for r in mpc[3:]), mpc
    runtime.store.close()
    runtime = start(t + 34 * p)
    after = cycle(runtime, t + 34 * p)
    assert after.startswith("mpc:") and "of 9 errors" in after, after
    runtime.store.close()
