"""OSQP (operator splitting, first order, with solution polishing) as a QP backend."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from models.control.mpc import SolveStatus
from models.control.solvers.qp import QP, QPResult, infinite_to


class OsqpBackend:
    name = "osqp"

    def __init__(self, tolerance: float = 1e-9) -> None:
        self.tolerance = tolerance

    def solve(self, qp: QP, time_limit_s: float, warm: QPResult | None = None) -> QPResult:
        import osqp

        n = qp.n
        a = sp.csc_matrix(np.vstack([qp.A, np.eye(n)]))
        big = 1e20  # OSQP's infinity
        low = infinite_to(big, np.concatenate([qp.lower, qp.lb]))
        high = infinite_to(big, np.concatenate([qp.upper, qp.ub]))
        solver = osqp.OSQP()
        solver.setup(
            sp.csc_matrix(sp.diags(qp.p_diag)),
            qp.q,
            a,
            low,
            high,
            verbose=False,
            eps_abs=self.tolerance,
            eps_rel=self.tolerance,
            max_iter=200000,
            polishing=True,
            time_limit=float(time_limit_s),
        )
        if warm is not None:
            solver.warm_start(x=warm.x, y=np.concatenate([warm.y, warm.y_bounds]))
        res = solver.solve(raise_error=False)
        status_name = str(res.info.status)
        low_name = status_name.lower()
        if low_name == "solved":
            status = SolveStatus.OPTIMAL
        elif "inaccurate" in low_name and "infeasible" not in low_name:
            status = SolveStatus.FEASIBLE
        elif "time" in low_name:
            status = SolveStatus.TIME_LIMIT
        elif "infeasible" in low_name:
            status = SolveStatus.INFEASIBLE
        else:
            status = SolveStatus.ERROR
        y = np.asarray(res.y) if res.y is not None else np.zeros(a.shape[0])
        x = np.asarray(res.x) if res.x is not None else np.full(n, np.nan)
        m = qp.A.shape[0]
        return QPResult(status, x, y[:m], y[m:], int(res.info.iter), f"osqp: {status_name}")
