"""The exact solver on the leak forms and the linear baseline: exact against brute force.

With the leak forms every unit of the unrolled ReLU graph still reaches later rows with
non-negative coefficients (``relu_graph.ReluGraph.check``), so the epigraph relaxation is exact:
the certified optimum is the best point of a dense grid of the input box, evaluated on the true
rollout. A one-model horizon (21 and 72 steps of 20 minutes) solves the same way.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from models.control.horizon import ONE_MODEL_STEPS, build_horizon
from models.control.mpc import MPCProblem, MPCSettings, SolveStatus
from models.control.solvers import solve
from models.control.solvers.relu_graph import ReluGraph
from models.icnn.network import ICNN, AffineStack
from models.icnn.rollout import Horizon, RolloutWindow

from form_cases import FORMS, random_form, random_window, simulate
from mpc_cases import banded_problem, random_network

COOLING = MPCSettings(mode="cooling", time_limit_s=30.0, max_heat_kwh=0.2)
HEATING = MPCSettings(mode="heating", time_limit_s=30.0, max_heat_kwh=0.2)
SLOW = pytest.mark.slow


def grid_search(problem: MPCProblem, points: int) -> tuple[float, float]:
    """(best cost, cost change to a neighbouring grid point) over a grid of the input box,
    each point judged on the true rollout (the shared loop) with its minimal slack."""
    u_min, u_max = problem.settings.input_bounds_kwh
    n = problem.n_steps
    axis = np.linspace(u_min, u_max, points)
    mesh = np.stack(np.meshgrid(*([axis] * n), indexing="ij"), axis=-1).reshape(-1, n)
    w = problem.window
    b = mesh.shape[0]
    batch = RolloutWindow(
        start_s=np.repeat(w.start_s, b),
        room_history_c=np.repeat(w.room_history_c, b, axis=0),
        neighbor_c=np.repeat(w.neighbor_c, b),
        ambient_c=np.repeat(w.ambient_c, b, axis=0),
        solar_w_m2=np.repeat(w.solar_w_m2, b, axis=0),
    )
    t = simulate(problem.horizon, batch, mesh * problem.step_periods[None, :])
    slack = np.maximum(t - problem.upper_c, 0.0)
    if problem.settings.enforce_lower_bound:
        slack = np.maximum(slack, problem.lower_c - t)
    st = problem.settings
    stage = st.input_weight * mesh**2 + st.slack_weight * slack**2 + st.slack_linear_weight * slack
    cost = np.sum(problem.step_periods * stage, axis=1)
    best = int(np.argmin(cost))
    grid = cost.reshape([points] * n)
    idx = np.unravel_index(best, grid.shape)
    around = []
    for offs in itertools.product((-1, 0, 1), repeat=n):
        j = tuple(int(i) + o for i, o in zip(idx, offs, strict=True))
        if all(0 <= k < points for k in j):
            around.append(grid[j])
    return float(cost[best]), float(max(around) - cost[best])


# the fast tier keeps the two-step daqp cases of the lightest forms; the rest take seconds each
@pytest.mark.parametrize(("steps", "solver"), [
    (2, "daqp"), pytest.param(3, "daqp", marks=SLOW), pytest.param(2, "clarabel", marks=SLOW)])
@pytest.mark.parametrize(
    "variant", [pytest.param(v, marks=SLOW) if v in ("stable", "mass") else v for v in FORMS])
def test_epigraph_qp_is_exact_against_brute_force(variant: str, steps: int, solver: str) -> None:
    for seed in range(2):
        rng = np.random.default_rng(10 * seed + steps)
        hz = Horizon.from_segments([(random_form(variant, rng), steps)])
        problem, _, _ = banded_problem(
            hz, random_window(hz, rng), upper_fraction=0.5, lower_fraction=None, settings=COOLING
        )
        sol = solve(problem, solver)
        assert sol.status == SolveStatus.OPTIMAL, sol.message
        np.testing.assert_array_equal(sol.room_temperature_c, problem.rollout(sol.u_kwh))
        assert sol.band_violation_k(problem) <= 1e-7
        best, tolerance = grid_search(problem, 201 if steps == 2 else 41)
        # The QP keeps BAND_MARGIN_K = 1e-8 K inside the band; where the best grid point lies
        # exactly on the bound (a model near-linear in the heat), that costs ~1e-7 relative.
        scale = 1e-6 * max(1.0, abs(best))
        assert sol.cost <= best + scale, (sol.cost, best)
        assert best - sol.cost <= tolerance + scale
        # the certificate's relaxed objective is the true cost of the plan: no gap
        assert sol.certificate is not None
        assert abs(sol.certificate.primal_objective - sol.cost) <= 1e-6 * max(1.0, sol.cost)


@pytest.mark.parametrize(
    "variant", [pytest.param(v, marks=SLOW) if v == "mass" else v for v in FORMS])
def test_lower_bound_is_met_by_the_sequential_method(variant: str) -> None:
    rng = np.random.default_rng(31)
    hz = Horizon.from_segments([(random_form(variant, rng), 2)])
    problem, _, _ = banded_problem(
        hz, random_window(hz, rng), upper_fraction=None, lower_fraction=0.5, settings=HEATING
    )
    sol = solve(problem, "clarabel")
    assert sol.has_plan and sol.band_violation_k(problem) <= 1e-7
    best, tolerance = grid_search(problem, 201)
    assert abs(sol.cost - best) <= tolerance + 1e-6 * max(1.0, best)
    if variant == "armax":  # linear: the lower bound is convex too, the first subproblem exact
        assert sol.cost <= best + 1e-6 * max(1.0, best)


@pytest.mark.parametrize("steps", [ONE_MODEL_STEPS[20], pytest.param(72, marks=SLOW)])
def test_one_model_horizon_solves_exactly(steps: int) -> None:
    rng = np.random.default_rng(steps)
    model = random_form("mass", rng)
    hz = build_horizon({20: model}, {20: steps})
    assert hz.n_steps == steps and hz.forecast_periods == steps
    problem, _, _ = banded_problem(
        hz, random_window(hz, rng), upper_fraction=0.5, lower_fraction=None, settings=COOLING
    )
    sol = solve(problem, "clarabel")
    assert sol.status == SolveStatus.OPTIMAL, sol.message
    assert sol.band_violation_k(problem) <= 1e-7
    assert 0.0 <= sol.duty(COOLING) <= 1.0
    # no feasible direction improves it: the optimum with the first move held differently costs more
    for du in (0.02, -0.02):
        u = sol.u_kwh.copy()
        u[0] = np.clip(u[0] + du, -0.2, 0.0)
        assert problem.evaluate(u)[2] >= sol.cost - 1e-9 * max(1.0, sol.cost)


@dataclasses.dataclass(frozen=True)
class LeakOnDifferences:
    """The paper's network with a leak fed back through its lagged differences (not exact)."""

    inner: ICNN
    row: np.ndarray

    def __getattr__(self, name: str) -> object:
        return getattr(self.inner, name)

    def predict(self, features: np.ndarray) -> np.ndarray:
        out: np.ndarray = self.inner.predict(features) + features @ self.row
        return out

    def affine_stack(self, context_features: np.ndarray) -> AffineStack:
        return dataclasses.replace(self.inner.affine_stack(context_features), linear=self.row)


def test_a_negative_coefficient_on_an_auxiliary_is_refused() -> None:
    """A leak on the paper's lagged differences would make the relaxation inexact: refused."""
    rng = np.random.default_rng(2)
    model = random_network("picnn", "mpc", 20, rng)
    hz = Horizon.from_segments([(model, 3)])
    win = random_window(hz, rng)
    ReluGraph.check(MPCProblem(hz, win, np.full(3, 0.0), np.full(3, 50.0), COOLING))
    row = np.zeros(model.n_features)
    row[model.schema.index("room_minus_ambient")] = -0.3  # fed back through delta_k
    leaky = Horizon.from_segments([(LeakOnDifferences(model, row), 3)])  # type: ignore[list-item]
    problem = MPCProblem(leaky, win, np.full(3, 0.0), np.full(3, 50.0), COOLING)
    with pytest.raises(ValueError, match="non-negative"):
        ReluGraph.check(problem)
    sol = solve(problem, "clarabel")
    assert sol.status == SolveStatus.ERROR and "non-negative" in sol.message


@SLOW  # simulates days and runs COBYLA
def test_bench_solver_takes_a_one_model_horizon_of_the_new_forms(tmp_path: Path) -> None:
    from models.icnn.artifact import save
    from service.cli import main

    from mpc_cases import simulated_table

    data = simulated_table(tmp_path / "data.csv", "2021-07-01", 4, seed=3)
    model = tmp_path / "m20.json"
    save(model, random_form("mass", np.random.default_rng(1)))
    out = tmp_path / "bench.json"
    argv = ["bench-solver", "--model", str(model), "--steps", "20:6", "--data", str(data)]
    argv += ["--cases", "2", "--solvers", "daqp,cobyla", "--out", str(out), "--seed", "2"]
    assert main(argv) == 0
    doc = json.loads(out.read_text())
    assert [s["step_minutes"] for s in doc["horizon"]] == [20] * 6
    exact = doc["solvers"]["daqp"]
    assert exact["max_violation_k"] <= 1e-7 and exact["max_gap_vs_cobyla_rel"] <= 1e-6
