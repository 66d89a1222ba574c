"""DAQP (dual active-set, C) as a QP backend: exact at its solution, fast on small dense QPs.

An active-set solution satisfies its active constraints to rounding, with the exact multipliers
of that set (nothing to polish). Where the Hessian is zero (the auxiliaries) DAQP runs
proximal-point iterations (``eps_prox``) towards a solution of the unregularised problem.
"""

from __future__ import annotations

from ctypes import c_int

import numpy as np

from models.control.mpc import SolveStatus
from models.control.solvers.qp import QP, QPResult, infinite_to

#: DAQP's infinity.
_BIG = 1e30
#: exit flags: 1 optimal, 2 optimal with soft constraints; negative: failure
_STATUS = {
    -1: (SolveStatus.INFEASIBLE, "infeasible"),
    -2: (SolveStatus.ERROR, "cycling"),
    -3: (SolveStatus.ERROR, "unbounded"),
    -4: (SolveStatus.TIME_LIMIT, "iteration limit"),
    -5: (SolveStatus.ERROR, "non-convex"),
    -6: (SolveStatus.ERROR, "initial working set overdetermined"),
}


class DaqpBackend:
    name = "daqp"

    def __init__(self, primal_tol: float = 1e-9, prox: float = 1e-6) -> None:
        self.primal_tol = primal_tol
        self.prox = prox

    def solve(self, qp: QP, time_limit_s: float, warm: QPResult | None = None) -> QPResult:
        import daqp

        n, m = qp.n, qp.m
        upper = infinite_to(_BIG, np.concatenate([qp.ub, qp.upper]))
        lower = infinite_to(_BIG, np.concatenate([qp.lb, qp.lower]))
        sense = np.zeros(n + m, dtype=c_int)
        options: dict[str, object] = {"primal_tol": self.primal_tol, "iter_limit": 20000}
        if np.any(qp.p_diag <= 0.0):
            options["eps_prox"] = self.prox
        if warm is not None:
            # the constraints active in a previous solution start the working set
            active = np.concatenate([warm.y_bounds, warm.y]) != 0.0
            sense[active] = 1
        x, _, flag, info = daqp.solve(
            np.diag(qp.p_diag), qp.q, qp.A, upper, lower, sense, **options
        )
        lam = np.asarray(info["lam"], dtype=np.float64)
        if flag >= 1:
            status, message = SolveStatus.OPTIMAL, "optimal"
        else:
            status, message = _STATUS.get(int(flag), (SolveStatus.ERROR, f"exit flag {flag}"))
        return QPResult(
            status=status,
            x=np.asarray(x, dtype=np.float64),
            y=lam[n:],
            y_bounds=lam[:n],
            iterations=int(info.get("iterations", 0)),
            message=f"daqp: {message}",
        )
