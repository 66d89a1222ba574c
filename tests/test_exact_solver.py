"""The exact solver's proofs: trivial optima, the certificate, never worse, branch and bound.

Two saved problems reproduce failures of the earlier solver on rooms the other tests do not use
(``tests/data``, written by ``mpc_cases.problem_document``):

* ``mpc_needless_cooling.json``: the simulated UMAR room's physics under synthetic weather of
  another seed, a year of data, networks trained with another seed. The earlier solver answered
  status "optimal", message "epigraph QP", cost 4.4e-4 with u ~ -0.009 kWh in every step, while
  no cooling meets the band (cost 0); its own certificate showed a duality gap of 5e-12 next to a
  dual residual of 4e-3, and nothing checked it.
* ``mpc_false_certificate_heavy_room.json``: a heavy room (air 6e5 J/K, mass 1.5e7 J/K), large
  windows (2.5 m2), weak neighbour coupling (20 W/K), undersized panels (60 W/K), cooling only,
  Basel typical-year weather. "optimal" at cost 5.2e-9 with u_0 = -6e-5 kWh; the optimum is 0.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from models.control.mpc import MPCProblem, MPCSettings, SolveStatus
from models.control.solvers import solve
from models.control.solvers.branch_and_bound import BranchAndBound, gap_tolerance
from models.control.solvers.brute_force import brute_force
from models.control.solvers.exact import solve_exact
from models.control.solvers.incumbent import Incumbent
from models.control.solvers.qp import QP, QPResult, dual_bound
from models.control.solvers.qp_clarabel import ClarabelBackend
from models.control.solvers.relu_graph import ReluGraph
from models.control.solvers.trivial import no_heat_is_optimal

from mpc_cases import banded_problem, horizon, problem_from_document, window

DATA = Path(__file__).parent / "data"
REGRESSIONS = ["mpc_needless_cooling.json", "mpc_false_certificate_heavy_room.json"]
COOLING = MPCSettings(mode="cooling", time_limit_s=30.0)
HEATING = MPCSettings(mode="heating", time_limit_s=30.0)


def load(name: str) -> MPCProblem:
    return problem_from_document(json.loads((DATA / name).read_text()))


def random_problem(seed: int, settings: MPCSettings, **fractions: float | None) -> MPCProblem:
    rng = np.random.default_rng(seed)
    hz = horizon("picnn", rng, n20=3, n180=0)
    return banded_problem(hz, window(hz, rng), settings=settings, **fractions)[0]


def within(cost: float, reference: float) -> bool:
    """cost <= reference, up to the optimality tolerance (1e-6 relative + 1e-9 absolute)."""
    return cost <= reference + gap_tolerance(reference)


# -- the two failures ---------------------------------------------------------------------------
@pytest.mark.parametrize("name", REGRESSIONS)
def test_regressions_no_cooling_is_returned_and_proven(name: str) -> None:
    problem = load(name)
    sol = solve(problem)
    assert sol.status == SolveStatus.OPTIMAL
    np.testing.assert_array_equal(sol.u_kwh, np.zeros(problem.n_steps))
    assert sol.cost == problem.evaluate(np.zeros(problem.n_steps))[2]
    assert sol.certificate is not None and sol.certificate.method.startswith("no heat")
    assert within(sol.cost, brute_force(problem, samples=2000, refine=4, hops=4).cost)


@pytest.mark.parametrize("name", REGRESSIONS)
def test_regressions_without_the_shortcut_the_search_proves_the_same(name: str) -> None:
    """The branch and bound alone (no trivial check) bounds the optimum within tolerance."""
    problem = load(name)
    graph = ReluGraph(problem)
    incumbent = Incumbent(problem, graph)
    backends = (ClarabelBackend(equilibrate=False),)
    result = BranchAndBound(problem, graph, backends, incumbent, time.perf_counter() + 30.0).run()
    zero = problem.evaluate(np.zeros(problem.n_steps))[2]
    assert incumbent.cost <= zero
    assert result.lower_bound <= incumbent.cost
    assert incumbent.cost - result.lower_bound <= gap_tolerance(incumbent.cost)


# -- trivial optima ---------------------------------------------------------------------------
@pytest.mark.slow  # four seeds of a five-step problem per case
@pytest.mark.parametrize(
    ("settings", "fractions"),
    [
        (COOLING, {"upper_fraction": 1.05, "lower_fraction": 0.5}),  # upper met, lower binds
        (HEATING, {"upper_fraction": 0.2, "lower_fraction": -0.05}),  # lower met, upper binds
    ],
)
def test_no_heat_is_proven_optimal_whatever_the_other_bound(settings, fractions) -> None:
    for seed in range(4):
        problem = random_problem(seed, settings, **fractions)
        assert no_heat_is_optimal(problem)
        sol = solve(problem)
        np.testing.assert_array_equal(sol.u_kwh, np.zeros(problem.n_steps))
        assert sol.status == SolveStatus.OPTIMAL and sol.certificate is not None
        assert sol.certificate.nodes == 0
        # the monotonicity argument, checked by search: nothing cheaper exists
        check = brute_force(problem, samples=3000, refine=4, hops=4)
        assert sol.cost <= check.cost


def test_no_heat_is_not_claimed_when_the_bound_heat_acts_on_is_missed() -> None:
    for seed in range(4):
        problem = random_problem(seed, COOLING, upper_fraction=0.98, lower_fraction=None)
        assert not no_heat_is_optimal(problem)
        sol = solve(problem)
        assert sol.status == SolveStatus.OPTIMAL and sol.cost > 0.0
        assert sol.cost < problem.evaluate(np.zeros(problem.n_steps))[2]


# -- the certificate --------------------------------------------------------------------------
def test_dual_bound_is_valid_for_any_multipliers_and_tight_at_the_optimum() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        n, m = 6, 9
        qp = QP(
            p_diag=np.r_[rng.uniform(0.5, 2.0, 3), np.zeros(3)],  # a zero Hessian block
            q=rng.normal(size=n),
            A=rng.normal(size=(m, n)),
            lower=np.r_[rng.uniform(-3, -1, 5), np.full(4, -np.inf)],
            upper=np.r_[np.full(5, np.inf), rng.uniform(1, 3, 4)],
            lb=np.full(n, -2.0),
            ub=np.full(n, 2.0),
        )
        best = ClarabelBackend(equilibrate=False).solve(qp, 10.0)
        optimum = qp.objective(best.x)
        assert dual_bound(qp, best.y) == pytest.approx(optimum, abs=1e-7)
        for _ in range(20):
            assert dual_bound(qp, best.y + rng.normal(0.0, 1.0, m)) <= optimum + 1e-9


class LyingBackend:
    """Says "optimal" about a point moved off the optimum, with made-up multipliers."""

    name = "liar"

    def __init__(self) -> None:
        self.inner = ClarabelBackend(equilibrate=False)

    def solve(self, qp: QP, time_limit_s: float, warm: QPResult | None = None) -> QPResult:
        r = self.inner.solve(qp, time_limit_s)
        width = np.where(np.isfinite(qp.ub - qp.lb), qp.ub - qp.lb, 0.0)
        x = np.clip(r.x + 0.05 * width, qp.lb, qp.ub)
        return replace(r, status=SolveStatus.OPTIMAL, x=x, y=1.5 * r.y + 0.1)


@pytest.mark.slow  # three seeds, every exact backend
def test_a_backend_status_is_not_a_proof() -> None:
    for seed in range(3):
        problem = random_problem(seed, COOLING, upper_fraction=0.5, lower_fraction=None)
        truth = solve(problem)
        assert truth.status == SolveStatus.OPTIMAL
        # a bounded search: with bounds this loose it would otherwise run to the time limit
        quick = MPCProblem(
            problem.horizon, problem.window, problem.lower_c, problem.upper_c,
            replace(problem.settings, time_limit_s=1.0),
        )  # fmt: skip
        alone = solve_exact(quick, (LyingBackend(),), "liar")
        # never a false "optimal": either the answer is right or the status says it is unproven
        if alone.status == SolveStatus.OPTIMAL:
            assert within(alone.cost, truth.cost)
        assert alone.certificate is not None and alone.certificate.lower_bound <= truth.cost + 1e-9
        refined = solve_exact(problem, (LyingBackend(), ClarabelBackend()), "liar+clarabel")
        assert refined.status == SolveStatus.OPTIMAL and within(refined.cost, truth.cost)


# -- never worse ----------------------------------------------------------------------------------
@pytest.mark.slow  # COBYLA on many problems
@pytest.mark.parametrize("settings", [COOLING, HEATING])
def test_never_worse_than_no_heat_full_heat_or_the_baseline(settings) -> None:
    u_min, u_max = settings.input_bounds_kwh
    for seed in range(3):
        problem = random_problem(seed, settings, upper_fraction=0.6, lower_fraction=0.3)
        sol = solve(problem)
        for plan in (np.zeros(3), np.full(3, u_min), np.full(3, u_max)):
            assert sol.cost <= problem.evaluate(plan)[2]
        assert within(sol.cost, solve(problem, "cobyla").cost)


# -- lower bounds: branch and bound ------------------------------------------------------------
@pytest.mark.parametrize("seed", range(4))
def test_lower_bound_problems_are_solved_to_a_proven_global_optimum(seed: int) -> None:
    problem = random_problem(seed, HEATING, upper_fraction=None, lower_fraction=0.5)
    sol = solve(problem)
    assert sol.status == SolveStatus.OPTIMAL, sol.message
    cert = sol.certificate
    assert cert is not None and cert.gap <= gap_tolerance(sol.cost)
    check = brute_force(problem, samples=5000, refine=8, hops=6)
    assert within(sol.cost, check.cost)  # never beaten by the search
    assert cert.lower_bound <= check.cost + 1e-12  # and the bound is below what it found


def test_at_the_time_limit_the_best_plan_comes_with_its_gap() -> None:
    problem = random_problem(1, HEATING, upper_fraction=None, lower_fraction=0.5)
    short = MPCProblem(
        problem.horizon, problem.window, problem.lower_c, problem.upper_c,
        replace(problem.settings, time_limit_s=1e-3),
    )  # fmt: skip
    sol = solve(short)
    assert sol.has_plan
    assert sol.status in (SolveStatus.TIME_LIMIT, SolveStatus.OPTIMAL)
    cert = sol.certificate
    assert cert is not None and cert.lower_bound <= sol.cost and np.isfinite(cert.gap)
    if sol.status == SolveStatus.TIME_LIMIT:
        assert "gap" in sol.message


@pytest.mark.parametrize("seed", range(3))
def test_the_box_implied_by_fixed_signs_keeps_every_point_of_the_region(seed: int) -> None:
    # _sign_box shrinks a node's box from its fixed unit signs (monotone pre-activations): every
    # sampled plan of the box on the fixed sides must lie in the shrunk box, and an emptied box
    # must hold no such plan.
    from models.control.solvers.branch_and_bound import _Node

    problem = random_problem(seed, HEATING, upper_fraction=None, lower_fraction=0.5)
    graph = ReluGraph(problem)
    search = BranchAndBound(
        problem, graph, [ClarabelBackend()], Incumbent(problem, graph), time.perf_counter() + 30
    )
    rng = np.random.default_rng(seed)
    u_min, u_max = problem.settings.input_bounds_kwh
    n = problem.n_steps
    samples = rng.uniform(u_min, u_max, size=(20000, n))
    pre_samples = graph.forward(samples)[1]
    lo, hi = np.full(n, u_min), np.full(n, u_max)
    pre = graph.forward(np.vstack([lo, hi]))[1]
    unstable = np.flatnonzero((pre[0] < 0) & (pre[1] > 0))
    assert unstable.size >= 3
    shrunk = emptied = 0
    for _ in range(30):
        units = rng.choice(unstable, size=int(rng.integers(1, 4)), replace=False)
        fixed = {int(j): int(rng.choice([-1, 1])) for j in units}
        node = _Node(lo.copy(), hi.copy(), pre[0], pre[1], fixed, -np.inf)
        inside = np.all([pre_samples[:, j] * sign >= 0 for j, sign in fixed.items()], axis=0)
        if not search._sign_box(node):
            emptied += 1
            assert not inside.any()
            continue
        assert np.all(node.lo <= node.hi)
        kept = samples[inside]
        assert np.all(kept >= node.lo - 1e-12) and np.all(kept <= node.hi + 1e-12)
        shrunk += int(np.any(node.lo > lo) or np.any(node.hi < hi))
        # the node's corner pre-activations are those of its (new) box
        assert np.allclose(
            graph.forward(np.vstack([node.lo, node.hi]))[1], [node.pre_lo, node.pre_hi]
        )
    assert shrunk + emptied > 0  # the test exercises the mechanism
