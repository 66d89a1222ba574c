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
        eye = np.eye(n)
        # Every finite one-sided bound becomes a row of G x + s = h, s >= 0.
        blocks = [
            (qp.A, qp.upper, 1.0),
            (qp.A, qp.lower, -1.0),
            (eye, qp.ub, 1.0),
            (eye, qp.lb, -1.0),
        ]
        g_parts, h_parts, keep = [], [], []
        for mat, bound, sign in blocks:
            finite = np.isfinite(bound)
            keep.append(finite)
            g_parts.append(sign * mat[finite])
            h_parts.append(sign * bound[finite])
        g = sp.csc_matrix(np.vstack(g_parts))
        h = np.concatenate(h_parts)
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.time_limit = float(time_limit_s)
        settings.tol_gap_abs = settings.tol_gap_rel = self.tolerance
        settings.tol_feas = self.tolerance
        settings.tol_ktratio = 1e-8
        settings.static_regularization_constant = self.regularization
        settings.equilibrate_enable = self.equilibrate
        solver = clarabel.DefaultSolver(
            sp.csc_matrix(sp.diags(qp.p_diag)), qp.q, g, h, [clarabel.NonnegativeConeT(h.size)],
            settings,
        )
        sol = solver.solve()
        z = np.asarray(sol.z)
        offsets = np.cumsum([0] + [int(k.sum()) for k in keep])
        parts = []
        for i, (mask, (_, _, sign)) in enumerate(zip(keep, blocks, strict=True)):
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
