"""A convex quadratic program in one standard form, and the interface of its backends.

    minimise 1/2 x^T P x + q^T x   subject to   lower <= A x <= upper,   lb <= x <= ub

Every backend takes a ``QP`` and returns a ``QPResult`` whose dual ``y`` (rows) and ``y_bounds``
(variable bounds) follow one sign convention: positive where an upper bound is active, negative
where a lower bound is. The certificate is then computed here, the same way for every backend.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from models.control.mpc import Certificate, SolveStatus

Array = NDArray[np.float64]


@dataclass(frozen=True)
class QP:
    """Data of a convex QP; infinite entries of lower, upper, lb, ub mean no bound. P is PSD."""

    P: sp.csc_matrix
    q: Array
    A: sp.csc_matrix
    lower: Array
    upper: Array
    lb: Array
    ub: Array

    @property
    def n(self) -> int:
        return int(self.q.shape[0])

    def objective(self, x: Array) -> float:
        return float(0.5 * x @ (self.P @ x) + self.q @ x)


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

    def solve(self, qp: QP, time_limit_s: float) -> QPResult: ...


def certificate(qp: QP, result: QPResult) -> Certificate:
    """Duality gap and KKT residuals of ``result`` for ``qp``, scale of the objective."""
    x, y, yb = result.x, result.y, result.y_bounds
    ax = qp.A @ x
    primal = max(
        float(np.max(np.maximum(ax - qp.upper, 0.0), initial=0.0)),
        float(np.max(np.maximum(qp.lower - ax, 0.0), initial=0.0)),
        float(np.max(np.maximum(x - qp.ub, 0.0), initial=0.0)),
        float(np.max(np.maximum(qp.lb - x, 0.0), initial=0.0)),
    )
    px = qp.P @ x
    dual = float(np.max(np.abs(px + qp.q + qp.A.T @ y + yb), initial=0.0))

    def support(y_part: Array, low: Array, high: Array) -> float:
        # sum of u_i y_i over y_i > 0 and l_i y_i over y_i < 0; an infinite bound with a
        # non-zero multiplier would make the dual -inf: count it as zero multiplier.
        pos = np.where(np.isfinite(high), high, 0.0) * np.maximum(y_part, 0.0)
        neg = np.where(np.isfinite(low), low, 0.0) * np.minimum(y_part, 0.0)
        return float(np.sum(pos) + np.sum(neg))

    primal_obj = qp.objective(x)
    dual_obj = -0.5 * float(x @ px) - support(y, qp.lower, qp.upper) - support(yb, qp.lb, qp.ub)
    return Certificate(
        primal_objective=primal_obj,
        duality_gap=primal_obj - dual_obj,
        primal_residual=primal,
        dual_residual=dual,
    )

