"""A convex quadratic program in one standard form, its backends' interface, and its proofs.

    minimise 1/2 x^T diag(p_diag) x + q^T x   subject to   lower <= A x <= upper,  lb <= x <= ub

Data are dense (tens to hundreds of variables). Every backend returns a ``QPResult`` whose duals
``y`` (rows) and ``y_bounds`` (variable bounds) are positive where an upper bound is active and
negative where a lower one is. What a backend says is not a proof: ``dual_bound`` turns *any*
multipliers into a valid lower bound on the optimal value (signs projected, the Lagrangian
minimised exactly over the variable box), so optimality is decided here, the same way for every
backend. The bound is ``-inf`` only for a variable without a Hessian term and with an infinite
bound on the side its Lagrangian pushes it to.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from models.control.mpc import SolveStatus

Array = NDArray[np.float64]


@dataclass(frozen=True)
class QP:
    """Data of a convex QP (see the module docstring); infinite bounds mean no bound.

    p_diag : shape (n,), the diagonal of the Hessian, >= 0
    q : shape (n,)
    A : shape (m, n), dense
    lower, upper : shape (m,)
    lb, ub : shape (n,)
    """

    p_diag: Array
    q: Array
    A: Array
    lower: Array
    upper: Array
    lb: Array
    ub: Array

    @property
    def n(self) -> int:
        return int(self.q.shape[0])

    @property
    def m(self) -> int:
        return int(self.A.shape[0])

    def objective(self, x: Array) -> float:
        return float(0.5 * np.sum(self.p_diag * x * x) + self.q @ x)


@dataclass(frozen=True)
class QPResult:
    status: SolveStatus
    x: Array
    y: Array
    y_bounds: Array
    iterations: int
    message: str = ""


class QPBackend(Protocol):
    name: str

    def solve(self, qp: QP, time_limit_s: float, warm: QPResult | None = None) -> QPResult: ...


def _sign_feasible(y: Array, low: Array, high: Array) -> Array:
    """Keep a positive multiplier only on a finite upper bound, a negative one on a finite lower."""
    y = np.asarray(y, dtype=np.float64)
    y = np.where(np.isfinite(y), y, 0.0)
    kept: Array = np.where(
        y > 0, np.where(np.isfinite(high), y, 0.0), np.where(np.isfinite(low), y, 0.0)
    )
    return kept


def dual_bound(qp: QP, y: Array) -> float:
    """A valid lower bound on the optimal value of ``qp`` from row multipliers ``y`` (m,).

    ``D(y) = min over lb <= x <= ub of 1/2 x'Px + q'x + sum_i y_i (a_i x - b_i(y_i))`` with
    ``b_i = upper_i`` for y_i > 0 and ``lower_i`` for y_i < 0, after the sign projection. For any
    feasible x every added term is <= 0, so D(y) <= f(x) <= f at the optimum.
    """
    yy = _sign_feasible(y, qp.lower, qp.upper)
    rhs = np.where(yy > 0, qp.upper, np.where(yy < 0, qp.lower, 0.0))
    c = qp.q + qp.A.T @ yy
    x = _box_minimiser(qp.p_diag, c, qp.lb, qp.ub)
    if x is None:
        return -np.inf
    return float(0.5 * np.sum(qp.p_diag * x * x) + c @ x - yy @ rhs)


def narrowed_bounds(
    qp: QP, y: Array, threshold: float, index: slice
) -> tuple[Array, Array] | None:
    """Bounds of the variables ``index`` beyond which ``dual_bound`` would reach ``threshold``.

    With the multipliers fixed the dual bound is a sum of one term per variable, so the values
    of x_i whose term alone lifts it to ``threshold`` can be cut off. Returns (low, high) arrays,
    or None when nothing below ``threshold`` is left. Every variable in ``index`` must have a
    positive Hessian entry.
    """
    yy = _sign_feasible(y, qp.lower, qp.upper)
    rhs = np.where(yy > 0, qp.upper, np.where(yy < 0, qp.lower, 0.0))
    c = qp.q + qp.A.T @ yy
    x = _box_minimiser(qp.p_diag, c, qp.lb, qp.ub)
    if x is None:
        return qp.lb[index].copy(), qp.ub[index].copy()
    terms = 0.5 * qp.p_diag * x * x + c * x
    bound = float(np.sum(terms) - yy @ rhs)
    p, ci = qp.p_diag[index], c[index]
    # keep {x_i : 1/2 p x_i^2 + c_i x_i < kappa_i}; a little slack against rounding
    kappa = threshold - bound + terms[index] + 1e-12 * (1.0 + abs(bound))
    disc = ci * ci + 2.0 * p * kappa
    if np.any(disc < 0.0):
        return None
    root = np.sqrt(disc)
    low = np.maximum(qp.lb[index], (-ci - root) / p)
    high = np.minimum(qp.ub[index], (-ci + root) / p)
    if np.any(low > high):
        return None
    return low, high


def _box_minimiser(p_diag: Array, c: Array, lb: Array, ub: Array) -> Array | None:
    """argmin of 1/2 p x^2 + c x over [lb, ub] per coordinate; None if unbounded below."""
    with np.errstate(divide="ignore", invalid="ignore"):
        curved = np.clip(-c / p_diag, lb, ub)
    flat = np.where(c > 0, lb, np.where(c < 0, ub, np.where(np.isfinite(lb), lb, ub)))
    flat = np.where(c == 0, np.clip(0.0, lb, ub), flat)
    x = np.where(p_diag > 0, curved, flat)
    if not np.all(np.isfinite(x)):
        return None
    return x


def residuals(qp: QP, x: Array) -> tuple[float, float]:
    """(largest constraint violation of x, largest violation of a variable bound), unscaled."""
    ax = qp.A @ x
    rows = max(
        float(np.max(ax - qp.upper, initial=0.0)),
        float(np.max(qp.lower - ax, initial=0.0)),
    )
    box = max(float(np.max(x - qp.ub, initial=0.0)), float(np.max(qp.lb - x, initial=0.0)))
    return rows, box


def infinite_to(value: float, array: Array) -> Array:
    """``array`` with its infinite entries replaced by +-value (for backends with a finite inf)."""
    return np.clip(array, -value, value)
