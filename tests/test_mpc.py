"""The MPC problem and its solvers against brute force, the true rollout and constructed cases."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from models.control.comfort import ComfortBand
from models.control.mpc import MPCProblem, MPCSettings, MPCSolution, SolveStatus
from models.control.solvers import SOLVERS, solve
from models.icnn.rollout import Horizon, RolloutWindow, rollout

from mpc_cases import T0_S, banded_problem, horizon, random_network, simulated_table, window

COOLING = MPCSettings(mode="cooling", time_limit_s=30.0)
HEATING = MPCSettings(mode="heating", time_limit_s=30.0)
EXACT = ("daqp", "clarabel")


def grid_search(problem: MPCProblem, points: int) -> tuple[float, float, np.ndarray]:
    """(best cost, local grid tolerance, argmin) over a dense grid of the input box.

    Costs are the true rollout with its minimal slack, evaluated with the batched rollout.
    The tolerance is the largest cost change to a neighbouring grid point of the minimiser: the
    continuous optimum lies within one cell of it.
    """
    u_min, u_max = problem.settings.input_bounds_kwh
    axis = np.linspace(u_min, u_max, points)
    n = problem.n_steps
    mesh = np.stack(np.meshgrid(*([axis] * n), indexing="ij"), axis=-1).reshape(-1, n)
    b = mesh.shape[0]
    w = problem.window
    batch = RolloutWindow(
        start_s=np.repeat(w.start_s, b),
        room_history_c=np.repeat(w.room_history_c, b, axis=0),
        neighbor_c=np.repeat(w.neighbor_c, b),
        ambient_c=np.repeat(w.ambient_c, b, axis=0),
        solar_w_m2=np.repeat(w.solar_w_m2, b, axis=0),
    )
    temps = rollout(problem.horizon, batch, mesh * problem.step_periods[None, :])
    t = temps.room_temperature_c
    st = problem.settings
    slack = np.maximum(np.maximum(t - problem.upper_c, 0.0), np.maximum(problem.lower_c - t, 0.0))
    cost = np.sum(
        problem.step_periods
        * (st.input_weight * mesh**2 + st.slack_weight * slack**2 + st.slack_linear_weight * slack),
        axis=1,
    )
    best = int(np.argmin(cost))
    grid = cost.reshape([points] * n)
    idx = np.unravel_index(best, grid.shape)
    neighbours = []
    for offs in itertools.product((-1, 0, 1), repeat=n):
        j = tuple(int(i) + o for i, o in zip(idx, offs, strict=True))
        if all(0 <= k < points for k in j):
            neighbours.append(grid[j])
    tolerance = float(max(neighbours) - cost[best])
    return float(cost[best]), tolerance, mesh[best]


def small_problem(arch: str, settings: MPCSettings, seed: int, n20: int, **fractions: float | None):
    rng = np.random.default_rng(seed)
    hz = horizon(arch, rng, n20=n20, n180=0)
    problem, t_none, t_full = banded_problem(hz, window(hz, rng), settings=settings, **fractions)
    return problem, t_none, t_full


def check_plan(problem: MPCProblem, sol: MPCSolution) -> None:
    """Every plan within the input bounds, and its trajectory the true rollout of its inputs."""
    assert sol.has_plan, sol.message
    u_min, u_max = problem.settings.input_bounds_kwh
    assert np.all(sol.u_kwh >= u_min) and np.all(sol.u_kwh <= u_max)
    np.testing.assert_array_equal(sol.room_temperature_c, problem.rollout(sol.u_kwh))
    np.testing.assert_array_equal(sol.slack_k, problem.minimal_slack(sol.room_temperature_c))
    assert sol.cost == problem.cost(sol.u_kwh, sol.slack_k)
    if sol.solver in EXACT:
        # The true rollout stays inside the band widened by the solver's own slack variables.
        assert sol.band_violation_k(problem) <= 1e-7


CASES = [
    # (arch, settings, bounds, decision steps) -- which comfort bound is active
    ("picnn", COOLING, {"upper_fraction": 0.5, "lower_fraction": None}, 2),
    ("ficnn", COOLING, {"upper_fraction": 0.3, "lower_fraction": None}, 2),
    ("picnn", COOLING, {"upper_fraction": -0.5, "lower_fraction": None}, 2),  # out of reach
    ("picnn", HEATING, {"upper_fraction": None, "lower_fraction": 0.5}, 2),
    ("ficnn", HEATING, {"upper_fraction": None, "lower_fraction": 0.7}, 2),
    ("picnn", COOLING, {"upper_fraction": 0.6, "lower_fraction": 0.2}, 3),  # both bounds
    ("ficnn", HEATING, {"upper_fraction": None, "lower_fraction": 0.5}, 3),
]


@pytest.mark.slow  # a dense grid of rollouts per case
@pytest.mark.parametrize(("arch", "settings", "bounds", "n20"), CASES)
def test_exact_solver_matches_dense_grid_search(arch, settings, bounds, n20) -> None:
    for seed in range(3):
        problem, _, _ = small_problem(arch, settings, seed, n20, **bounds)
        best, tolerance, _ = grid_search(problem, 301 if n20 == 2 else 61)
        scale = 1e-9 * max(1.0, abs(best))
        for solver in EXACT:
            sol = solve(problem, solver)
            check_plan(problem, sol)
            # Proven optimal, lower bounds included ...
            assert sol.status == SolveStatus.OPTIMAL, sol.message
            cert = sol.certificate
            assert cert is not None and cert.gap <= 1e-6 * abs(sol.cost) + 1e-9
            # ... within the grid's resolution of the best grid point, at least as good as
            # every grid point, and the proven bound is below every one of them.
            assert abs(best - sol.cost) <= tolerance + scale, (sol.cost, best, tolerance)
            assert sol.cost <= best + scale, (sol.cost, best)
            assert cert.lower_bound <= best + scale


@pytest.mark.parametrize("arch", ["picnn", "ficnn"])
def test_relaxation_is_exact_in_value_with_upper_bounds(arch) -> None:
    rng = np.random.default_rng(11)
    for _ in range(5):
        hz = horizon(arch, rng)
        problem, _, _ = banded_problem(
            hz,
            window(hz, rng),
            upper_fraction=rng.uniform(0.1, 0.9),
            lower_fraction=None,
            settings=COOLING,
        )
        sol = solve(problem, "clarabel")
        check_plan(problem, sol)
        assert sol.status == SolveStatus.OPTIMAL
        cert = sol.certificate
        assert cert is not None
        # The objective on the true rollout equals the relaxed optimum ...
        assert abs(sol.cost - cert.primal_objective) <= 1e-6 * max(abs(sol.cost), 1e-3)
        # ... and the relaxed optimum is certified by its dual.
        assert abs(cert.duality_gap) <= 1e-6 * max(abs(sol.cost), 1e-3)
        assert cert.primal_residual <= 1e-7 and cert.dual_residual <= 1e-6


@pytest.mark.parametrize(
    "solver",
    [pytest.param(s, marks=pytest.mark.slow) if s == "cobyla" else s for s in sorted(SOLVERS)],
)  # COBYLA takes seconds where the QP solvers take milliseconds
@pytest.mark.parametrize(
    ("settings", "fraction", "margin_k"),
    [(COOLING, 1.0, None), (COOLING, 0.5, 0.15), (HEATING, 1.0, None), (HEATING, 0.6, 0.1)],
)
def test_slack_is_zero_whenever_a_plan_inside_the_band_exists(
    solver, settings, fraction, margin_k
) -> None:
    """The constant plan u = fraction * (full heat) stays inside the band by construction.

    With ``margin_k`` the band is that plan's trajectory +- margin (both bounds can bind); without,
    the band's upper (cooling) or lower (heating) bound is halfway between no heat and full heat.
    """
    rng = np.random.default_rng(5)
    hz = horizon("picnn", rng)
    win = window(hz, rng)
    u_min, u_max = settings.input_bounds_kwh
    full = u_min if settings.mode == "cooling" else u_max
    probe = MPCProblem(hz, win, np.full(5, -100.0), np.full(5, 100.0), settings)
    t_none, t_full = probe.rollout(np.zeros(5)), probe.rollout(np.full(5, full))
    t_plan = probe.rollout(np.full(5, fraction * full))
    if margin_k is None:
        middle = 0.5 * (t_none + t_full)
        far = np.full(5, 100.0)
        lower, upper = (-far, middle) if settings.mode == "cooling" else (middle, far)
    else:
        lower, upper = t_plan - margin_k, t_plan + margin_k
    problem = MPCProblem(hz, win, lower, upper, settings)
    assert np.all((t_plan >= lower) & (t_plan <= upper)), "a plan inside the band must exist"
    sol = solve(problem, solver)
    check_plan(problem, sol)
    assert np.max(sol.slack_k) <= 1e-6


def test_out_of_reach_band_uses_full_cooling_and_reports_slack() -> None:
    rng = np.random.default_rng(8)
    hz = horizon("picnn", rng)
    problem, _, _ = banded_problem(
        hz, window(hz, rng), upper_fraction=-1.0, lower_fraction=None, settings=COOLING
    )
    sol = solve(problem, "clarabel")
    check_plan(problem, sol)
    assert np.all(sol.slack_k > 0)
    assert sol.u_kwh[0] == pytest.approx(COOLING.input_bounds_kwh[0], abs=1e-6)
    assert sol.duty(COOLING) == pytest.approx(1.0, abs=1e-5)


@pytest.mark.slow  # COBYLA
def test_exact_solver_is_never_worse_than_cobyla() -> None:
    rng = np.random.default_rng(21)
    for arch, settings, bounds in [
        ("picnn", COOLING, {"upper_fraction": 0.4, "lower_fraction": None}),
        ("ficnn", HEATING, {"upper_fraction": None, "lower_fraction": 0.6}),
    ]:
        hz = horizon(arch, rng)
        problem, _, _ = banded_problem(hz, window(hz, rng), settings=settings, **bounds)
        exact, baseline = solve(problem, "clarabel"), solve(problem, "cobyla")
        check_plan(problem, exact)
        check_plan(problem, baseline)
        assert exact.cost <= baseline.cost * (1 + 1e-6) + 1e-12


def test_time_limit_and_failures_are_statuses_not_exceptions() -> None:
    rng = np.random.default_rng(2)
    hz = horizon("picnn", rng)
    tiny = MPCSettings(mode="heating", time_limit_s=1e-6)
    problem, _, _ = banded_problem(
        hz, window(hz, rng), upper_fraction=None, lower_fraction=0.5, settings=tiny
    )
    for name in SOLVERS:
        sol = solve(problem, name)
        assert sol.status in (SolveStatus.TIME_LIMIT, SolveStatus.ERROR, SolveStatus.FEASIBLE)
        if sol.has_plan:
            check_plan(problem, sol)
        assert 0.0 <= sol.duty(tiny) <= 1.0

    # An "amos" network is not convex along rollouts: the exact solver refuses, with a status.
    amos = Horizon.from_segments([(random_network("picnn", "amos", 20, rng), 3)])
    win = window(amos, rng)
    problem = MPCProblem(amos, win, np.full(3, 22.0), np.full(3, 25.0), COOLING)
    sol = solve(problem, "clarabel")
    assert sol.status == SolveStatus.ERROR and not sol.has_plan
    assert "mpc" in sol.message
    assert sol.duty(COOLING) == 0.0
    assert solve(problem, "no-such-solver").status == SolveStatus.ERROR


def test_duty_cycle_from_first_input() -> None:
    def plan(u0: float) -> MPCSolution:
        u = np.array([u0, 0.0])
        return MPCSolution("x", SolveStatus.OPTIMAL, u, u, u, 0.0, 0.0)

    assert plan(-0.3).duty(COOLING) == pytest.approx(0.5)
    assert plan(0.45).duty(HEATING) == pytest.approx(0.75)
    assert plan(-0.9).duty(COOLING) == 1.0
    assert plan(0.2).duty(COOLING) == 0.0  # heat requested in cooling mode: valve shut
    assert plan(float("nan")).duty(COOLING) == 0.0


def test_problem_checks_its_data() -> None:
    rng = np.random.default_rng(0)
    hz = horizon("picnn", rng)
    win = window(hz, rng)
    problem = MPCProblem.build(hz, win, ComfortBand(), COOLING)
    # 2016-07-01 12:00 UTC is 14:00 in Zurich (summer time): the steps end at 14:20 .. 21:00
    # local time, all inside the day band.
    assert problem.upper_c.tolist() == [25.0] * 5
    assert problem.lower_c.tolist() == [22.0] * 5
    bad = RolloutWindow(
        win.start_s, win.room_history_c.copy(), win.neighbor_c, win.ambient_c, win.solar_w_m2
    )
    bad.room_history_c[0, -1] = np.nan
    with pytest.raises(ValueError, match="room_history_c"):
        MPCProblem(hz, bad, problem.lower_c, problem.upper_c, COOLING)
    with pytest.raises(ValueError, match="lower_c"):
        MPCProblem(hz, win, problem.upper_c, problem.upper_c, COOLING)
    with pytest.raises(ValueError, match="lower_c: expected 5"):
        MPCProblem(hz, win, np.zeros(2), problem.upper_c, COOLING)
    assert T0_S % 1200 == 0


@pytest.fixture(scope="module")
def trained_problems(
    model_pair: list[Path], tmp_path_factory: pytest.TempPathFactory
) -> list[MPCProblem]:
    """States of a simulated June for the session's trained 20- and 180-minute PICNN."""
    from models.icnn.artifact import load
    from models.icnn.dataset import load_base_grid

    data = tmp_path_factory.mktemp("trained") / "data.csv"
    simulated_table(data, "2021-06-01", 20, seed=3)
    grid = load_base_grid(data).grid
    nets = [load(path).icnn for path in model_pair]
    assert [net.step_minutes for net in nets] == [20, 180]
    hz = Horizon.from_segments([(nets[0], 3), (nets[1], 2)])
    from models.icnn.rollout import valid_starts

    starts = valid_starts(grid, hz)
    heat = grid.heat_energy_kwh[np.isfinite(grid.heat_energy_kwh)]
    settings = MPCSettings(max_heat_kwh=float(-heat.min()), time_limit_s=30.0)
    problems = []
    for j in starts[:: max(1, starts.size // 6)][:6]:
        win = RolloutWindow.from_grid(grid, hz, np.array([j]))
        problems.append(MPCProblem.build(hz, win, ComfortBand(upper_day_c=24.0), settings))
    return problems


def test_exact_solver_on_trained_networks_is_exact_and_not_worse_than_cobyla(
    trained_problems: list[MPCProblem],
) -> None:
    needs_cooling = [p for p in trained_problems if np.any(p.minimal_slack(p.rollout(np.zeros(5))))]
    assert needs_cooling, "the states must include some where the band binds without cooling"
    for problem in trained_problems:
        exact = solve(problem, "clarabel")
        check_plan(problem, exact)
        if exact.status == SolveStatus.OPTIMAL:
            assert exact.certificate is not None
            rel = abs(exact.cost - exact.certificate.primal_objective)
            assert rel <= 1e-6 * max(abs(exact.cost), 1e-3)
        baseline = solve(problem, "cobyla")
        check_plan(problem, baseline)
        assert exact.cost <= baseline.cost * (1 + 1e-6) + 1e-9
