"""Clarabel (interior point, Rust) as a QP backend."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from models.control.mpc import SolveStatus
from models.control.solvers.qp import QP, QPResult


class ClarabelBackend:
    name = "clarabel"

    def __init__(
        self,
        tolerance: float = 1e-10,
        regularization: float = 1e-8,
        equilibrate: bool = True,
    ) -> None:
        self.tolerance = tolerance
        self.regularization = regularization
        self.equilibrate = equilibrate

    def solve(self, qp: QP, time_limit_s: float, warm: QPResult | None = None) -> QPResult:
        import clarabel

        n = qp.n
        # Every finite one-sided bound becomes a row of G x + s = h, s >= 0: the rows of A (upper
        # bounds, then lower ones), then the variable bounds.
        up, low = np.isfinite(qp.upper), np.isfinite(qp.lower)
        ub, lb = np.isfinite(qp.ub), np.isfinite(qp.lb)
        keep = [up, low, ub, lb]
        signs = (1.0, -1.0, 1.0, -1.0)
        eye = np.eye(n)
        g = sp.csc_matrix(np.vstack([qp.A[up], -qp.A[low], eye[ub], -eye[lb]]))
        h = np.concatenate([qp.upper[up], -qp.lower[low], qp.ub[ub], -qp.lb[lb]])
        index = np.arange(n)
        p = sp.csc_matrix((qp.p_diag, (index, index)), shape=(n, n))
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.time_limit = float(time_limit_s)
        settings.tol_gap_abs = settings.tol_gap_rel = self.tolerance
        settings.tol_feas = self.tolerance
        settings.tol_ktratio = 1e-8
        settings.static_regularization_constant = self.regularization
        settings.equilibrate_enable = self.equilibrate
        cones = [clarabel.NonnegativeConeT(h.size)]
        solver = clarabel.DefaultSolver(p, qp.q, g, h, cones, settings)
        sol = solver.solve()
        z = np.asarray(sol.z)
        offsets = np.cumsum([0] + [int(k.sum()) for k in keep])
        parts = []
        for i, (mask, sign) in enumerate(zip(keep, signs, strict=True)):
            full = np.zeros(mask.size)
            full[mask] = sign * z[offsets[i] : offsets[i + 1]]
            parts.append(full)
        status_name = str(sol.status)
        if status_name.endswith("Solved") and not status_name.endswith("AlmostSolved"):
            status = SolveStatus.OPTIMAL
        elif "MaxTime" in status_name:
            status = SolveStatus.TIME_LIMIT
        elif "Infeasible" in status_name:
            status = SolveStatus.INFEASIBLE
        elif status_name.endswith("AlmostSolved"):
            status = SolveStatus.FEASIBLE
        else:
            status = SolveStatus.ERROR
        return QPResult(
            status=status,
            x=np.asarray(sol.x),
            y=parts[0] + parts[1],
            y_bounds=parts[2] + parts[3],
            iterations=int(sol.iterations),
            message=f"clarabel: {status_name}",
        )
