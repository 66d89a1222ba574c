"""The epigraph relaxation of the ReLU rollout on a box of inputs: one QP per branch-and-bound node.

Each ``z = relu(a)`` becomes ``z >= a, z >= 0``; the units stable on the box (their corner
pre-activations ``[l_j, h_j]`` of one sign) are substituted, and each unstable one adds the chord
``z <= h_j (a - l_j) / (h_j - l_j)`` and ``z <= max(h_j, 0)``. A node may fix an unstable unit's
sign, elastically (``a >= -e`` or ``a <= e`` at a cost of ``ELASTIC_COST (e + e^2 / 2)``), so the
QP is never infeasible. Every true point of the node satisfies the QP, so its optimum is a lower
bound on the node. Fact 1: with upper comfort bounds only the relaxation is exact (every weight
on a z is non-negative, so the relaxed temperatures bound the true ones from above). Fact 2: the
lower bounds are not convex in u; they hold on the relaxed temperatures, exactly once no unit is
left unstable.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from models.control.mpc import MPCProblem
from models.control.solvers.qp import QP, QPResult
from models.control.solvers.relu_graph import ACTIVE, INACTIVE, RELAXED, ReluGraph

Array = NDArray[np.float64]

#: Rounding guard on the corner bounds of the auxiliaries (relative and absolute).
BOUND_GUARD = 1e-9
#: Cost per unit of violation of a fixed sign (see ``relax``).
ELASTIC_COST = 1e6


@dataclass(frozen=True)
class Relaxation:
    """The QP of one node; variables ``x = [u (S), eps (S), z (m)]``.

    ``qp`` is the relaxation itself, the one lower bounds are computed on; ``primal_qp(margin)``
    is the same with the comfort band narrowed by ``margin`` K, the one a plan is taken from (an
    interior-point backend meets its constraints only to its tolerance).
    """

    problem: MPCProblem
    qp: QP
    relaxed: NDArray[np.int64]
    pre: Array  # (n_units, K) pre-activation expressions
    lower_pre: Array  # (m,) l_j of the relaxed units
    upper_pre: Array  # (m,) h_j of the relaxed units
    comfort_rows: slice  # rows of the comfort constraints
    chord_rows: slice  # rows of the chord constraints

    @property
    def n_steps(self) -> int:
        return self.problem.n_steps

    def inputs(self, x: Array) -> Array:
        return x[: self.n_steps]

    def primal_qp(self, margin_k: float) -> QP:
        """The QP with the comfort rows tightened by ``margin_k``."""
        if margin_k == 0.0:
            return self.qp
        rows = self.comfort_rows
        upper, lower = self.qp.upper.copy(), self.qp.lower.copy()
        upper[rows] = upper[rows] - margin_k
        lower[rows] = lower[rows] + margin_k
        return replace(self.qp, upper=upper, lower=lower)

    def branching_scores(self, result: QPResult) -> Array:
        """How much each relaxed unit's hull gap costs the bound, shape (m,).

        The chord's multiplier (the bound's sensitivity to tightening it) times the unit's gap
        between the relaxed output and the ReLU of its relaxed pre-activation at the solution.
        """
        m = self.relaxed.size
        if m == 0:
            return np.zeros(0)
        s = self.n_steps
        x = result.x
        z = x[2 * s : 2 * s + m]
        basis = np.concatenate([[1.0], x[:s], z])
        pre = self.pre[self.relaxed] @ basis
        gap = np.maximum(z - np.maximum(pre, 0.0), 0.0)
        weight = np.abs(result.y[self.chord_rows])
        scores: Array = gap * (weight + 1e-12)
        return scores


#: Tighten unit bounds from their expressions on nodes with fixed signs (see ``_tighten``).
TIGHTEN = True


def _tighten(
    graph: ReluGraph,
    state: NDArray[np.int64],
    hi: Array,
    pre_hi: Array,
    forms: tuple[Array, Array, NDArray[np.int64]],
) -> tuple[Array, Array, NDArray[np.int64], Array]:
    """Upper pre-activation bounds on a node whose signs are partly fixed.

    The corner bound h_j holds on the whole box; on the node's region (the box and the fixed
    signs) the unit's pre-activation expression, maximised over u <= hi and the relaxed outputs
    z <= their h (every coefficient is non-negative), can be lower: an inactive fixed unit no
    longer feeds it. A unit whose bound falls to zero is inactive on the region.
    """
    temperature, pre, relaxed = forms
    for _ in range(2):
        top = pre @ np.concatenate([[1.0], hi, np.maximum(pre_hi[relaxed], 0.0)])
        pre_hi = np.minimum(pre_hi, top)
        dead = (state == RELAXED) & (pre_hi <= 0.0)
        if not dead.any():
            break
        state[dead] = INACTIVE
        temperature, pre, relaxed = graph.affine(state)
    return temperature, pre, relaxed, pre_hi


def relax(
    graph: ReluGraph,
    lo: Array,
    hi: Array,
    pre_lo: Array,
    pre_hi: Array,
    fixed: dict[int, int] | None = None,
    lower_tangent: tuple[Array, Array] | None = None,
) -> Relaxation:
    """The relaxation on the box [lo, hi] whose corners have pre-activations pre_lo, pre_hi.

    ``fixed`` maps unstable units to +1 (active side) or -1 (inactive side).
    ``lower_tangent = (G, rhs)`` replaces the lower comfort rows by ``G u + eps >= rhs``, the
    rollout's tangent at a point, which lies below the convex rollout: the QP is then a
    *restriction* whose every plan is feasible for the true model (``local_search``).
    """
    problem = graph.problem
    s = problem.n_steps
    st = problem.settings
    state = graph.pattern_on_box(pre_lo, pre_hi)
    fixed = fixed or {}
    for unit, sign in fixed.items():
        state[unit] = ACTIVE if sign > 0 else INACTIVE
    temperature, pre, relaxed = graph.affine(state)
    if fixed and TIGHTEN:
        temperature, pre, relaxed, pre_hi = _tighten(
            graph, state, hi, pre_hi, (temperature, pre, relaxed)
        )
    m = relaxed.size
    signed = np.array(sorted(fixed), dtype=np.int64)
    f = signed.size
    n = 2 * s + m + f

    def over_x(expr: Array) -> tuple[Array, Array]:
        """Expression rows (r, K) as coefficient rows over x (r, n) and their constants."""
        rows = np.zeros((expr.shape[0], n))
        rows[:, :s] = expr[:, 1 : 1 + s]
        rows[:, 2 * s : 2 * s + m] = expr[:, 1 + s :]
        return rows, expr[:, 0]

    blocks: list[tuple[Array, Array, Array]] = []  # (rows, lower, upper)
    t_rows, t_const = over_x(temperature)
    eye_eps = np.zeros((s, n))
    eye_eps[:, s : 2 * s] = np.eye(s)
    blocks.append((t_rows - eye_eps, np.full(s, -np.inf), problem.upper_c - t_const))
    if st.enforce_lower_bound and lower_tangent is None:
        blocks.append((t_rows + eye_eps, problem.lower_c - t_const, np.full(s, np.inf)))
    elif st.enforce_lower_bound and lower_tangent is not None:
        g_rows = eye_eps.copy()
        g_rows[:, :s] = lower_tangent[0]
        blocks.append((g_rows, lower_tangent[1], np.full(s, np.inf)))
    comfort_rows = slice(0, s * len(blocks))
    guard_lo = BOUND_GUARD * (1.0 + np.abs(pre_lo[relaxed]))
    guard_hi = BOUND_GUARD * (1.0 + np.abs(pre_hi[relaxed]))
    low_j, high_j = pre_lo[relaxed] - guard_lo, pre_hi[relaxed] + guard_hi
    chord_start = comfort_rows.stop
    if m:
        p_rows, p_const = over_x(pre[relaxed])
        eye_z = np.zeros((m, n))
        eye_z[:, 2 * s : 2 * s + m] = np.eye(m)
        blocks.append((eye_z - p_rows, p_const, np.full(m, np.inf)))  # z >= a
        chord_start += m
        slope = high_j / (high_j - low_j)
        blocks.append(
            (eye_z - slope[:, None] * p_rows, np.full(m, -np.inf), slope * (p_const - low_j))
        )
    chord_rows = slice(chord_start, chord_start + m)
    if f:
        # sign * a + e >= 0 with the elastic e = x[2 S + m + i]
        signs = np.array([fixed[int(u)] for u in signed], dtype=np.float64)
        rows, const = over_x(pre[signed])
        rows = signs[:, None] * rows
        rows[:, 2 * s + m :] = np.eye(f)
        blocks.append((rows, -signs * const, np.full(f, np.inf)))
    a = np.vstack([b[0] for b in blocks])
    p_diag = np.zeros(n)
    p_diag[:s] = 2.0 * st.input_weight * problem.step_periods
    p_diag[s : 2 * s] = 2.0 * st.slack_weight * problem.step_periods
    p_diag[2 * s + m :] = ELASTIC_COST
    q = np.zeros(n)
    q[s : 2 * s] = st.slack_linear_weight * problem.step_periods
    q[2 * s + m :] = ELASTIC_COST
    elastic_high = np.maximum(np.abs(pre_lo[signed]), np.abs(pre_hi[signed])) + 1.0
    lb = np.concatenate([lo, np.zeros(s), np.zeros(m), np.zeros(f)])
    ub = np.concatenate([hi, np.full(s, np.inf), high_j, elastic_high])
    qp = QP(
        p_diag=p_diag,
        q=q,
        A=a,
        lower=np.concatenate([b[1] for b in blocks]),
        upper=np.concatenate([b[2] for b in blocks]),
        lb=lb,
        ub=ub,
    )
    return Relaxation(problem, qp, relaxed, pre, low_j, high_j, comfort_rows, chord_rows)
