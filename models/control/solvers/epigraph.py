"""The exact solver: the epigraph quadratic program of the ReLU rollout, and the lower bound.

Upper comfort bounds (design note, fact 1). With ReLU activations and the "mpc" constraints
(every A_i, B_i >= 0 and every feature coefficient on earlier predictions >= 0), the rollout is a
composition of max-affine maps with non-negative weights. The leak forms and the linear baseline
add a linear term to each step's change; written over the network outputs
(``models.icnn.output_basis``) their rollouts keep non-negative coefficients on every auxiliary,
which the QP checks when it is built (a linear model has no auxiliary at all). Replacing each
``z = relu(a)`` by the
two linear constraints ``z >= a``, ``z >= 0`` gives a convex QP in (u, eps, z) whose feasible
points all satisfy ``z >= true activation`` (by induction over layers and steps, because every
weight that multiplies a z is non-negative). Hence the relaxed temperature bounds the true one from
above, a relaxed-feasible (u, eps) is feasible for the true rollout, and the true optimum (with
z at its true values) is relaxed-feasible: the optimal values coincide. The auxiliary z may come
back inflated, which is why every plan is re-evaluated on the true rollout and only u is kept.

Lower comfort bounds (fact 2) are not convex in u. They are handled by the convex-concave
procedure: at the iterate u_j the true trajectory T(u) is convex, so its tangent lies below it:
``T(u) >= T(u_j) + G_j (u - u_j)``. Imposing ``T(u_j) + G_j (u - u_j) >= T_min - eps`` is a
conservative, affine constraint; each subproblem is the QP above plus these rows, every iterate is
feasible for the true model, and the cost never increases (u_j itself is feasible for the next
subproblem). The QP is never given a lower comfort bound on its auxiliary variables: they could be
inflated to meet it for free.

Bounds on the auxiliaries. Every true activation is non-decreasing in u, so over the input box it
lies between its values at u = u_min and u = u_max in every step. Giving z exactly these bounds
keeps the true point feasible and every feasible z above the true activation, so the relaxation
stays exact; it fixes dead units at zero and makes the feasible set compact, which the interior
point and active-set backends need on badly scaled networks.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from models.control.mpc import (
    Certificate,
    MPCProblem,
    MPCSolution,
    SolveStatus,
    no_plan,
    solution_from_plan,
)
from models.control.solvers.qp import QP, QPBackend, QPResult, certificate
from models.icnn.output_basis import exactness_violation, output_basis

Array = NDArray[np.float64]

#: Relative negative coefficient on an auxiliary above which the relaxation is refused.
EXACTNESS_TOLERANCE = 1e-9
#: Lower-bound violation on the true rollout below which it counts as met, K.
LOWER_BOUND_TOLERANCE_K = 1e-7
MAX_CCP_ITERATIONS = 30
#: The QP keeps this far inside the comfort band, K. A backend meets its constraints to about
#: 1e-10; without the margin a plan on the bound could exceed it by that much on the true
#: rollout, and the linear slack penalty would turn 4e-10 K into a visible cost.
BAND_MARGIN_K = 1e-8
CCP_RELATIVE_DECREASE = 1e-9


class EpigraphQP:
    """The relaxed QP of one MPC problem; variables x = [u (S), eps (S), z of every step].

    ``qp()`` returns it scaled and without the dead units (see there); x[u_slice] and
    x[eps_slice] of its solution are u and eps themselves.
    """

    def __init__(self, problem: MPCProblem) -> None:
        for step in problem.horizon.steps:
            if not step.model.rollout_convex:
                raise ValueError(
                    "the exact solver needs models convex along rollouts ('mpc' networks, "
                    f"the leak forms, armax); got {step.model.name}"
                )
        self.problem = problem
        n_steps = problem.n_steps
        self.u_slice = slice(0, n_steps)
        self.eps_slice = slice(n_steps, 2 * n_steps)
        # Offsets of every step's layer outputs z_{s,i+1}; the last layer (width 1) is w_s.
        offset = 2 * n_steps
        self.layer_offsets: list[list[int]] = []
        # the output unit w_s of each step (-1: a linear model's step has none)
        self.w_index = np.full(n_steps, -1, dtype=np.int64)
        for s, stack in enumerate(problem.stacks):
            offs = []
            for c in stack.c:
                offs.append(offset)
                offset += c.shape[0]
            self.layer_offsets.append(offs)
            if offs:
                self.w_index[s] = offs[-1]
        self.n = offset
        self._base = self._assemble()
        self._z_bounds = self._activation_bounds()
        self._cols = self._columns()

    def _activations(self, u: Array) -> Array:
        """True activations of every layer of every step, laid out like x[2 S:]."""
        pb = self.problem
        values = np.zeros(self.n)
        delta = np.zeros(pb.n_steps)
        for s, stack in enumerate(pb.stacks):
            feats = pb.step_features(s, delta, u)
            z = np.zeros(0)
            for i, (a, b, c) in enumerate(zip(stack.a, stack.b, stack.c, strict=True)):
                z = np.maximum(a @ z + b @ feats + c, 0.0)
                off = self.layer_offsets[s][i]
                values[off : off + z.size] = z
            delta[s] = float(stack.predict(feats))
        return values

    def _activation_bounds(self) -> tuple[Array, Array, NDArray[np.bool_]]:
        """Guarded (low, high) bounds of every auxiliary, and which variables to keep.

        A unit whose activation is zero even at u = u_max is dead on the whole input box: its
        variable is removed (it is zero), its epigraph row stays as ``pre-activation <= 0``.
        """
        u_min, u_max = self.problem.settings.input_bounds_kwh
        n_steps = self.problem.n_steps
        low = self._activations(np.full(n_steps, u_min))
        high = self._activations(np.full(n_steps, u_max))
        keep = np.ones(self.n, dtype=bool)
        keep[2 * n_steps :] = high[2 * n_steps :] > 0.0
        # Rounding guard: the bounds are attained exactly by the true point at the box corners.
        low_g, high_g = low - 1e-9 * (1.0 + np.abs(low)), high + 1e-9 * (1.0 + np.abs(high))
        # A box much narrower than the guard leaves an interior point no room: keep only its
        # lower bound (still valid and exact), not the upper one.
        high_g[high - low < 1e-6 * (1.0 + np.abs(high))] = np.inf
        return low_g, high_g, keep

    def _assemble(self) -> tuple[sp.csc_matrix, Array, Array]:
        """Epigraph rows and upper comfort rows: (A, l, u).

        Features and temperatures are written over (1, w, q) (``output_basis``), w the output
        units; the relaxation is refused unless every auxiliary enters every later row with a
        non-negative coefficient (then it is exact, see the module docstring).
        """
        pb = self.problem
        n_steps = pb.n_steps
        periods = pb.step_periods
        basis = output_basis(pb.expressions, pb.stacks, pb.initial_temperature_c)
        violation = exactness_violation(basis, pb.stacks)
        if violation > EXACTNESS_TOLERANCE:
            raise ValueError(
                f"the epigraph QP would not be exact: an auxiliary reaches a later row with a "
                f"negative coefficient ({violation:.3g} relative)"
            )
        has = basis.has_output
        w_cols = self.w_index[has]
        rows: list[Array] = [np.zeros((0, self.n))]
        lows: list[Array] = [np.zeros(0)]
        for s, stack in enumerate(pb.stacks):
            for i, (a, b, c) in enumerate(zip(stack.a, stack.b, stack.c, strict=True)):
                width = c.shape[0]
                block = np.zeros((width, self.n))
                out = self.layer_offsets[s][i]
                block[:, out : out + width] = np.eye(width)
                if i > 0:
                    prev = self.layer_offsets[s][i - 1]
                    block[:, prev : prev + a.shape[1]] -= a
                block[:, w_cols] -= (b @ basis.features_w[s])[:, has]
                block[:, self.u_slice] -= (b @ basis.features_q[s]) * periods[None, :]
                rows.append(block)
                lows.append(b @ basis.features_const[s] + c)
        epi = np.vstack(rows)
        epi_low = np.concatenate(lows)
        # T_s = T_const + T_w w + T_q q <= upper_s + eps_s
        upper = np.zeros((n_steps, self.n))
        upper[:, w_cols] = basis.temperature_w[:, has]
        upper[:, self.u_slice] = basis.temperature_q * periods[None, :]
        upper[np.arange(n_steps), n_steps + np.arange(n_steps)] = -1.0
        upper_rhs = pb.upper_c - BAND_MARGIN_K - basis.temperature_const
        a = np.vstack([epi, upper])
        low = np.concatenate([epi_low, np.full(n_steps, -np.inf)])
        high = np.concatenate([np.full(epi.shape[0], np.inf), upper_rhs])
        return sp.csc_matrix(a), low, high

    def _columns(self) -> _Columns:
        """Everything of the QP that does not change between subproblems: the columns.

        Each auxiliary is scaled by its range (and each row, in ``qp``, by its largest
        coefficient), so the backends see numbers near one whatever the network's magnitudes;
        u and eps keep scale one, so x[u_slice] and x[eps_slice] of the scaled problem are u
        and eps themselves. Dead units are dropped here.
        """
        pb = self.problem
        n_steps = pb.n_steps
        st = pb.settings
        diag = np.zeros(self.n)
        diag[self.u_slice] = 2.0 * st.input_weight * pb.step_periods
        diag[self.eps_slice] = 2.0 * st.slack_weight * pb.step_periods
        linear = np.zeros(self.n)
        linear[self.eps_slice] = st.slack_linear_weight * pb.step_periods
        u_min, u_max = st.input_bounds_kwh
        z_low, z_high, keep = self._z_bounds
        lb = np.maximum(z_low, 0.0)
        ub = z_high.copy()
        lb[self.u_slice], ub[self.u_slice] = u_min, u_max
        lb[self.eps_slice], ub[self.eps_slice] = 0.0, np.inf
        col = np.ones(self.n)
        aux = slice(2 * n_steps, self.n)
        width = ub[aux] - lb[aux]
        col[aux] = np.where(np.isfinite(width), np.maximum(width, 1.0), 1.0)
        col = col[keep]
        base, low, high = self._base
        return _Columns(
            keep=keep,
            scale=col,
            P=sp.diags(diag[keep] * col**2, format="csc"),
            q=linear[keep] * col,
            lb=lb[keep] / col,
            ub=ub[keep] / col,
            base_rows=sp.csc_matrix(sp.csc_matrix(base)[:, keep] @ sp.diags(col)),
            base_lower=low,
            base_upper=high,
        )

    def qp(self, lower_rows: tuple[Array, Array] | None = None) -> QP:
        """The QP; ``lower_rows = (G, rhs)`` adds ``G u + eps >= rhs`` (linearised lower bound)."""
        cols = self._cols
        a, low, high = cols.base_rows, cols.base_lower, cols.base_upper
        if lower_rows is not None:
            n_steps = self.problem.n_steps
            g, rhs = lower_rows
            extra = np.zeros((n_steps, self.n))
            extra[:, self.u_slice] = g
            extra[:, self.eps_slice] = np.eye(n_steps)
            extra_cols = sp.csc_matrix(extra[:, cols.keep] * cols.scale[None, :])
            a = sp.vstack([a, extra_cols], format="csc")
            low = np.concatenate([low, rhs])
            high = np.concatenate([high, np.full(n_steps, np.inf)])
        row_norm = np.asarray(abs(a).max(axis=1).todense()).ravel()
        row = 1.0 / np.where(row_norm > 0, row_norm, 1.0)
        return QP(
            P=cols.P,
            q=cols.q,
            A=sp.csc_matrix(sp.diags(row) @ a),
            lower=low * row,
            upper=high * row,
            lb=cols.lb,
            ub=cols.ub,
        )


@dataclass(frozen=True)
class _Columns:
    keep: NDArray[np.bool_]
    scale: Array
    P: sp.csc_matrix
    q: Array
    lb: Array
    ub: Array
    base_rows: sp.csc_matrix
    base_lower: Array
    base_upper: Array


def snap_to_bounds(problem: MPCProblem, u: Array, relative: float = 1e-4) -> Array:
    """Move inputs within ``relative`` of the box's width onto its bound, if that costs nothing.

    An interior-point solution never reaches a bound exactly: "no heat" comes back as -5e-7 kWh.
    The snapped plan is kept only when its true cost is not higher.
    """
    u_min, u_max = problem.settings.input_bounds_kwh
    tol = relative * (u_max - u_min)
    snapped = np.where(u - u_min < tol, u_min, np.where(u_max - u < tol, u_max, u))
    if np.array_equal(snapped, u):
        return u
    return snapped if problem.evaluate(snapped)[2] <= problem.evaluate(u)[2] else u


def _linearised_lower_rows(problem: MPCProblem, u: Array) -> tuple[Array, Array]:
    """(G, rhs) of T(u_j) + G (u - u_j) >= T_min - eps, as G u + eps >= T_min - T(u_j) + G u_j."""
    temperature, jac = problem.rollout_jacobian(u)
    return jac, problem.lower_c + BAND_MARGIN_K - temperature + jac @ u


def solve_exact(problem: MPCProblem, backend: QPBackend, name: str) -> MPCSolution:
    """Solve ``problem`` by the epigraph QP (and the convex-concave procedure for lower bounds)."""
    start = time.perf_counter()
    limit = problem.settings.time_limit_s

    def remaining() -> float:
        return limit - (time.perf_counter() - start)

    def run(qp: QP) -> QPResult:
        return backend.solve(qp, max(remaining(), 1e-3))

    try:
        epi = EpigraphQP(problem)
        qp = epi.qp()
        result = run(qp)
        if result.status not in (SolveStatus.OPTIMAL, SolveStatus.FEASIBLE):
            return no_plan(
                problem, name, result.status, time.perf_counter() - start, result.message
            )
        u = snap_to_bounds(problem, result.x[epi.u_slice])
        temperature = problem.rollout(u)
        lower_met = np.all(temperature >= problem.lower_c - LOWER_BOUND_TOLERANCE_K)
        if not problem.settings.enforce_lower_bound or lower_met:
            # The relaxation of the full problem (lower bounds dropped) is solved exactly and its
            # solution meets the lower bounds: globally optimal for the full problem.
            return solution_from_plan(
                problem,
                name,
                result.status,
                u,
                time.perf_counter() - start,
                iterations=result.iterations,
                certificate=certificate(qp, result),
                solver_slack_k=result.x[epi.eps_slice].copy(),
                message="epigraph QP",
            )
        return _convex_concave(problem, epi, run, u, start, name, remaining)
    except Exception as exc:  # a solver must never raise into the control loop
        return no_plan(problem, name, SolveStatus.ERROR, time.perf_counter() - start, repr(exc))


def _starts(problem: MPCProblem, u_upper: Array) -> list[Array]:
    """Linearisation points of the multi-start convex-concave procedure.

    The lower bound makes the problem non-convex with several local optima (heat early or heat
    late); each start is the upper-bound-only optimum with one step, or every step, moved to
    the input bound that raises the temperature most (u_max: the rollout is non-decreasing in u).
    """
    u_help = problem.settings.input_bounds_kwh[1]
    starts = [u_upper, np.full(problem.n_steps, u_help)]
    for k in range(problem.n_steps):
        start = u_upper.copy()
        start[k] = u_help
        starts.append(start)
    return starts


@dataclass(frozen=True)
class _Iterate:
    u: Array
    cost: float
    certificate: Certificate | None = None
    solver_slack_k: Array | None = None


@dataclass
class _RunStats:
    runs: int = 0
    subproblems: int = 0
    iterations: int = 0
    timed_out: bool = False


Runner = Callable[[QP], QPResult]


def _convex_concave(
    problem: MPCProblem,
    epi: EpigraphQP,
    run: Runner,
    u_upper: Array,
    start: float,
    name: str,
    remaining: Callable[[], float],
) -> MPCSolution:
    """Best of the sequential convex runs from every start in ``_starts``."""
    u0 = np.clip(u_upper, *problem.settings.input_bounds_kwh)
    best = _Iterate(u0, problem.evaluate(u0)[2])
    stats = _RunStats()
    for point in _starts(problem, u0):
        found = _ccp_run(problem, epi, run, point, remaining, stats)
        if found is not None and found.cost < best.cost:
            best = found
        if stats.timed_out:
            break
    message = f"sequential convex: {stats.runs} starts, {stats.subproblems} subproblems"
    if stats.timed_out:
        message += "; stopped at the time limit"
    return solution_from_plan(
        problem,
        name,
        SolveStatus.TIME_LIMIT if stats.timed_out else SolveStatus.FEASIBLE,
        best.u,
        time.perf_counter() - start,
        iterations=stats.iterations,
        certificate=best.certificate,
        message=message,
        solver_slack_k=best.solver_slack_k,
    )


def _ccp_run(
    problem: MPCProblem,
    epi: EpigraphQP,
    run: Runner,
    u0: Array,
    remaining: Callable[[], float],
    stats: _RunStats,
) -> _Iterate | None:
    """One convex-concave run from the linearisation point ``u0``; None if nothing was solved.

    From the second subproblem on, the previous iterate is feasible for the next subproblem, so
    the cost never increases; the run stops when it no longer decreases.
    """
    bounds = problem.settings.input_bounds_kwh
    point = np.clip(u0, *bounds)
    best: _Iterate | None = None
    stats.runs += 1
    for _ in range(MAX_CCP_ITERATIONS):
        if remaining() <= 0:
            stats.timed_out = True
            break
        qp = epi.qp(_linearised_lower_rows(problem, point))
        result = run(qp)
        stats.subproblems += 1
        stats.iterations += result.iterations
        if result.status not in (SolveStatus.OPTIMAL, SolveStatus.FEASIBLE):
            stats.timed_out = stats.timed_out or result.status == SolveStatus.TIME_LIMIT
            break
        candidate = snap_to_bounds(problem, np.clip(result.x[epi.u_slice], *bounds))
        cost = problem.evaluate(candidate)[2]
        if best is not None and cost >= best.cost:
            break
        decrease = np.inf if best is None else best.cost - cost
        best = _Iterate(candidate, cost, certificate(qp, result), result.x[epi.eps_slice].copy())
        point = candidate
        if decrease <= CCP_RELATIVE_DECREASE * max(abs(cost), 1e-12):
            break
    return best
