"""A proven global optimum of the MPC problem: branch and bound over the input box.

A node is a box of inputs, optionally with the signs of some unstable units fixed; its bound is
the optimum of the epigraph relaxation (``epigraph.relax``), certified by ``qp.dual_bound``
whatever the backend's accuracy. Boxes are narrowed by monotone probing before their QP and by
the QP's own dual bound after it (``qp.narrowed_bounds``), halved while many units are unstable,
then split by fixing unit signs, which makes a leaf exact. Every plan evaluated is offered to
the incumbent. The search ends when every node's bound is within the tolerance of the
incumbent's cost, which is then optimal to within
``OPTIMALITY_GAP_REL * |cost| + OPTIMALITY_GAP_ABS``, or at the deadline.
"""

from __future__ import annotations

import heapq
import itertools
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from models.control.mpc import MPCProblem, SolveStatus
from models.control.solvers import local_search
from models.control.solvers.epigraph import Relaxation, relax
from models.control.solvers.incumbent import Incumbent
from models.control.solvers.qp import (
    QPBackend,
    QPResult,
    dual_bound,
    narrowed_bounds,
    residuals,
)
from models.control.solvers.relu_graph import ReluGraph

Array = NDArray[np.float64]

#: The proven optimality gap that earns the status "optimal": relative and absolute parts.
OPTIMALITY_GAP_REL = 1e-6
OPTIMALITY_GAP_ABS = 1e-9
#: A node's QP counts as solved when its own duality gap is within this (relative, absolute):
#: an order finer than the optimality gap, so that node bounds do not eat it.
QP_GAP_REL = 1e-8
QP_GAP_ABS = 1e-11
#: The comfort band is narrowed by this in the QP a plan is taken from, K (an interior-point
#: backend meets its constraints only to its tolerance).
BAND_MARGIN_K = 1e-9
#: Unit phase (fix a unit's sign) once a box holds at most this many unstable units, or at most
#: MAX_UNITS_ON_SMALL_BOX on a box no wider than MAX_WIDTH_FOR_UNIT_BRANCHING of the input
#: range in every input; box phase (halve the box) before.
MAX_UNITS_FOR_UNIT_BRANCHING = 6
MAX_UNITS_ON_SMALL_BOX = 40
MAX_WIDTH_FOR_UNIT_BRANCHING = 0.25
#: Probing: slices per input and rounds per box (more were measured not to pay).
PROBE_SLICES = 8
PROBE_ROUNDS = 2
DEMOTE_AFTER = 10
#: A node's box is narrowed by its dual bound (``_narrow``) when that removes more than NARROW_MIN
#: of its width in some input, and solved again at most NARROW_ROUNDS times (docs/decisions.md).
NARROW_ROUNDS = 0
NARROW_MIN = 0.05
#: Nodes between two true-cost descents from the most promising node's plan.
DESCENT_EVERY = 25
#: Largest violation of a QP's constraints at which its point counts as feasible.
FEASIBILITY_TOL = 1e-9
#: Slices per input of the box tightening implied by fixed signs (``_sign_box``; 0: off).
SIGN_BOX_SLICES = 8
#: A box is halved along one of the inputs at least this share of its widest input's width.
SPLIT_WIDTH_SHARE = 0.5


def gap_tolerance(cost: float) -> float:
    """Largest proven gap at which a plan of this cost is called optimal."""
    return OPTIMALITY_GAP_REL * abs(cost) + OPTIMALITY_GAP_ABS


@dataclass
class _Node:
    lo: Array
    hi: Array
    pre_lo: Array
    pre_hi: Array
    fixed: dict[int, int]
    bound: float
    branch_unit: int = -1
    plan: Array | None = None  # the plan of the node's relaxation
    input_scores: Array | None = None  # how much each input's width costs the bound, per kWh


@dataclass
class SearchResult:
    """What the search proved: its lower bound on the optimal cost, and how it got there."""

    lower_bound: float
    nodes: int = 0  # relaxations solved
    probed_away: int = 0  # boxes discarded by probing alone
    qps: int = 0
    timed_out: bool = False
    unresolved: int = 0  # leaves whose QP no backend could certify
    root_objective: float = float("nan")
    root_duality_gap: float = float("nan")
    root_primal_residual: float = float("nan")
    root_dual_residual: float = float("nan")

    def status(self, incumbent_cost: float) -> SolveStatus:
        if incumbent_cost - self.lower_bound <= gap_tolerance(incumbent_cost):
            return SolveStatus.OPTIMAL
        return SolveStatus.TIME_LIMIT if self.timed_out else SolveStatus.FEASIBLE


class BranchAndBound:
    """The search of the module docstring for one problem.

    ``backends`` are tried in turn on a node whose QP the previous one did not certify: the
    first is the solver's own, the others refine it. A backend that failed to certify
    DEMOTE_AFTER nodes in a row moves to the end of the list for the rest of the search.
    """

    def __init__(
        self,
        problem: MPCProblem,
        graph: ReluGraph,
        backends: Sequence[QPBackend],
        incumbent: Incumbent,
        deadline: float,
    ) -> None:
        self.problem = problem
        self.graph = graph
        self.backends = list(backends)
        self._misses = 0
        self.incumbent = incumbent
        self.deadline = deadline
        self.result = SearchResult(lower_bound=-np.inf)
        st = problem.settings
        self._input_w = problem.step_periods * st.input_weight
        u_min, u_max = st.input_bounds_kwh
        self._range = u_max - u_min
        self._heap: list[tuple[float, int, _Node]] = []
        self._count = itertools.count()
        self._unresolved_bounds: list[float] = []
        self._root_plan: Array | None = None
        self._pruned_bound = np.inf

    # -- the search ------------------------------------------------------------------------
    def run(self) -> SearchResult:
        u_min, u_max = self.problem.settings.input_bounds_kwh
        n = self.problem.n_steps
        self._box_node(np.full(n, u_min), np.full(n, u_max), -np.inf, root=True)
        if self._heap:
            # the root did not settle it: find good plans before branching
            first = self._root_plan if self._root_plan is not None else self.incumbent.u_kwh
            for start in local_search.starts(self.problem, first):
                self.result.qps += local_search.convex_concave(
                    self.problem, self.graph, self.backends, self.incumbent, start, self.deadline
                )
        # Descents pay only in long searches (docs/decisions.md): the first comes after
        # DESCENT_EVERY nodes.
        last_descent = self.result.nodes
        while self._heap:
            if self.result.nodes - last_descent >= DESCENT_EVERY:
                # from the plan of the most promising node: where a better plan is likeliest
                plan = self._heap[0][2].plan
                if plan is not None:
                    self._descend(plan)
                last_descent = self.result.nodes
            bound, _, node = heapq.heappop(self._heap)
            if self._prune(bound):
                # every open node's bound is at least this one's
                self._heap.clear()
                break
            if time.perf_counter() > self.deadline:
                heapq.heappush(self._heap, (bound, next(self._count), node))
                self.result.timed_out = True
                break
            self._branch(node)
        if self.result.timed_out:
            # stopped early: at least a locally optimal plan (a few milliseconds more)
            self._descend(self.incumbent.u_kwh, deadline=time.perf_counter() + 0.05)
        open_bounds = [b for b, _, _ in self._heap]
        candidates = [*open_bounds, *self._unresolved_bounds, self._pruned_bound]
        candidates.append(self.incumbent.cost)
        self.result.lower_bound = float(min(candidates))
        self.result.unresolved = len(self._unresolved_bounds)
        return self.result

    def _descend(self, u: Array, deadline: float | None = None) -> None:
        end = self.deadline if deadline is None else deadline
        cost = self.incumbent.costs
        self.incumbent.offer(local_search.descend(self.problem, u, deadline=end, cost=cost))

    def _closed(self, bound: float) -> bool:
        return bound >= self.incumbent.cost - gap_tolerance(self.incumbent.cost)

    def _prune(self, bound: float) -> bool:
        """True if a node of this bound can be discarded; the proof keeps the lowest such bound."""
        if not self._closed(bound):
            return False
        self._pruned_bound = min(self._pruned_bound, bound)
        return True

    def _branch(self, node: _Node) -> None:
        """Split the node: halve its box while many units are unstable, else fix one unit's sign.

        The box is halved along the input whose width costs the bound most (among those at least
        SPLIT_WIDTH_SHARE as wide as the widest); any split is valid, the choice only decides how
        soon the bounds meet the incumbent.
        """
        state = self.graph.pattern_on_box(node.pre_lo, node.pre_hi)
        unstable = [j for j in np.flatnonzero(state < 0) if int(j) not in node.fixed]
        width = (node.hi - node.lo) / self._range
        small = float(np.max(width)) <= MAX_WIDTH_FOR_UNIT_BRANCHING
        few = len(unstable) <= (MAX_UNITS_ON_SMALL_BOX if small else MAX_UNITS_FOR_UNIT_BRANCHING)
        if not node.fixed and not few:
            i = int(np.argmax(width))
            if node.input_scores is not None:
                # among the inputs at least half as wide as the widest (so that the box keeps
                # shrinking in every input), the one whose width costs the bound most
                weighted = node.input_scores * (node.hi - node.lo)
                eligible = width >= SPLIT_WIDTH_SHARE * width[i]
                if float(np.max(weighted[eligible])) > 0.0:
                    i = int(np.argmax(np.where(eligible, weighted, -1.0)))
            middle = 0.5 * (node.lo[i] + node.hi[i])
            for a, b in ((node.lo[i], middle), (middle, node.hi[i])):
                lo, hi = node.lo.copy(), node.hi.copy()
                lo[i], hi[i] = a, b
                self._box_node(lo, hi, node.bound)
            return
        for sign in (1, -1):
            fixed = dict(node.fixed)
            fixed[node.branch_unit] = sign
            child = _Node(node.lo, node.hi, node.pre_lo, node.pre_hi, fixed, node.bound)
            if SIGN_BOX_SLICES and not self._sign_box(child):
                self.result.probed_away += 1
                continue
            self._solve(child)

    def _sign_box(self, node: _Node) -> bool:
        """Shrink the node's box to what its fixed signs allow; False if nothing is left.

        The pre-activations are non-decreasing in every input, so a unit fixed inactive bounds
        each input from above (below the first slice point where the unit is positive with the
        others at ``lo``) and a unit fixed active from below. The box keeps every point of the
        node's region; its corners are rolled out again.
        """
        units = np.array(list(node.fixed), dtype=np.int64)
        signs = np.array(list(node.fixed.values()))
        down, up = units[signs < 0], units[signs > 0]
        lo, hi = node.lo, node.hi
        n = self.problem.n_steps
        k = SIGN_BOX_SLICES
        t = lo[:, None] + (hi - lo)[:, None] * np.linspace(0.0, 1.0, k + 1)[None, :]  # (S, k+1)
        low_pts = np.repeat(lo[None, None, :], n * (k + 1), axis=0).reshape(n, k + 1, n)
        high_pts = np.repeat(hi[None, None, :], n * (k + 1), axis=0).reshape(n, k + 1, n)
        for i in range(n):
            low_pts[i, :, i] = t[i]
            high_pts[i, :, i] = t[i]
        points = np.concatenate([low_pts.reshape(-1, n), high_pts.reshape(-1, n)])
        temperature, pre = self.graph.forward(points)
        self.incumbent.offer_batch(points, temperature)
        pre_low = pre[: n * (k + 1)].reshape(n, k + 1, -1)
        pre_high = pre[n * (k + 1) :].reshape(n, k + 1, -1)
        new_lo, new_hi = lo.copy(), hi.copy()
        for i in range(n):
            if down.size:
                # monotone in t: True up to some slice, False after
                over = np.flatnonzero(np.any(pre_low[i][:, down] > 0.0, axis=1))
                if over.size:
                    if over[0] == 0:
                        return False
                    new_hi[i] = t[i, over[0]]
            if up.size:
                under = np.flatnonzero(np.any(pre_high[i][:, up] < 0.0, axis=1))
                if under.size:
                    if under[-1] == k:
                        return False
                    new_lo[i] = t[i, under[-1]]
        if np.any(new_lo > new_hi):
            return False  # the two kinds of signs exclude each other
        if np.array_equal(new_lo, lo) and np.array_equal(new_hi, hi):
            return True
        corners = np.vstack([new_lo, new_hi])
        temperature, pre = self.graph.forward(corners)
        self.incumbent.offer_batch(corners, temperature)
        node.lo, node.hi, node.pre_lo, node.pre_hi = new_lo, new_hi, pre[0], pre[1]
        return True

    def _box_node(self, lo: Array, hi: Array, parent_bound: float, root: bool = False) -> None:
        # Not at the root: there the incumbent is only no heat or full heat, probing rarely
        # narrows the box, and an upper-bound problem ends at the root anyway.
        box = (lo, hi) if root else self._probe(lo, hi)
        if box is None:
            self.result.probed_away += 1
            return
        lo, hi = box
        temperature, pre = self.graph.forward(np.vstack([lo, hi]))
        self.incumbent.offer_batch(np.vstack([lo, hi]), temperature)
        self._solve(_Node(lo, hi, pre[0], pre[1], {}, parent_bound), root=root)

    def _solve(self, node: _Node, root: bool = False) -> None:
        for _ in range(NARROW_ROUNDS + 1):
            self.result.nodes += 1
            relaxation = relax(self.graph, node.lo, node.hi, node.pre_lo, node.pre_hi, node.fixed)
            bound, result = self._bound(relaxation)
            if root and result is not None:
                self._record_root(relaxation, result, bound)
                self._root_plan = np.clip(relaxation.inputs(result.x), node.lo, node.hi)
                root = False
            node.bound = max(node.bound, bound)
            if self._prune(node.bound):
                return
            change = "same" if result is None else self._narrow(node, relaxation, result)
            if change == "empty":
                return
            if change == "same":
                break
        if relaxation.relaxed.size == 0:
            # exact on its region, yet not certified by any backend: keep its bound
            self._unresolved_bounds.append(node.bound)
            return
        scores = np.ones(relaxation.relaxed.size)
        if result is not None:
            node.plan = relaxation.inputs(result.x).copy()
            scores = relaxation.branching_scores(result)
            # a unit's score spread over the inputs by its pre-activation's slope in each: the
            # input whose width moves the costly units most is the one a box split should halve
            slopes = relaxation.pre[relaxation.relaxed][:, 1 : 1 + self.problem.n_steps]
            node.input_scores = (scores + 1e-12) @ slopes
        # a narrowed box may have made some of the relaxation's units stable
        still = (node.pre_lo[relaxation.relaxed] < 0) & (node.pre_hi[relaxation.relaxed] > 0)
        if not still.any():
            self._solve(node)  # every unit it branched on is settled on the narrowed box
            return
        node.branch_unit = int(relaxation.relaxed[int(np.argmax(np.where(still, scores, -1.0)))])
        heapq.heappush(self._heap, (node.bound, next(self._count), node))

    def _narrow(self, node: _Node, relaxation: Relaxation, result: QPResult) -> str:
        """Cut off inputs whose Lagrangian bound alone reaches the incumbent (``narrowed_bounds``).

        "narrowed" if the box shrank by more than NARROW_MIN of its width in some input (the node
        is then solved again on the smaller box), "empty" if nothing of it is left, "same"
        otherwise.
        """
        if not self.problem.settings.input_weight > 0:
            return "same"
        cost = self.incumbent.cost
        # half the tolerance: what is cut off keeps a bound strictly inside the tolerance
        threshold = cost - 0.5 * gap_tolerance(cost)
        s = self.problem.n_steps
        narrowed = narrowed_bounds(relaxation.qp, result.y, threshold, slice(0, s))
        if narrowed is None:
            self._pruned_bound = min(self._pruned_bound, threshold)
            return "empty"
        lo, hi = narrowed
        shrink = np.max(((lo - node.lo) + (node.hi - hi)) / np.maximum(node.hi - node.lo, 1e-300))
        if not shrink > NARROW_MIN:
            return "same"
        self._pruned_bound = min(self._pruned_bound, threshold)
        node.lo, node.hi = lo, hi
        temperature, pre = self.graph.forward(np.vstack([lo, hi]))
        self.incumbent.offer_batch(np.vstack([lo, hi]), temperature)
        node.pre_lo, node.pre_hi = pre[0], pre[1]
        return "narrowed"

    # -- one node's bound --------------------------------------------------------------------
    def _bound(self, relaxation: Relaxation) -> tuple[float, QPResult | None]:
        """Certified lower bound of the node and the backend result it came from."""
        exact_qp = relaxation.qp
        primal_qp = relaxation.primal_qp(BAND_MARGIN_K)
        best_bound, best = -np.inf, None
        warm: QPResult | None = None
        for k, backend in enumerate(list(self.backends)):
            left = self.deadline - time.perf_counter()
            result = backend.solve(primal_qp, max(left, 1e-3), warm)
            self.result.qps += 1
            if not np.all(np.isfinite(result.x)) or result.status not in (
                SolveStatus.OPTIMAL,
                SolveStatus.FEASIBLE,
            ):
                if k == 0:
                    self._demote_first(False)
                continue
            bound = dual_bound(exact_qp, result.y)
            self.incumbent.offer(relaxation.inputs(result.x))
            if bound > best_bound or best is None:
                best_bound, best = max(bound, best_bound), result
            objective = exact_qp.objective(result.x)
            # a negative gap means the point is outside the QP's feasible set (its objective
            # bounds nothing), not that the bound is tight: the next backend is tried
            tolerance = QP_GAP_REL * abs(objective) + QP_GAP_ABS
            certified = -tolerance <= objective - bound <= tolerance
            # A feasible point below the incumbent shows that even the exact bound of this node
            # could not discard it: the node is branched on, a refined bound would be wasted.
            feasible = max(residuals(primal_qp, result.x)) <= FEASIBILITY_TOL
            useful = certified or (feasible and not self._closed(objective))
            if k == 0:
                self._demote_first(useful)
            if useful or self._closed(best_bound):
                break
            warm = result
        return best_bound, best

    def _demote_first(self, certified: bool) -> None:
        self._misses = 0 if certified else self._misses + 1
        if self._misses >= DEMOTE_AFTER and len(self.backends) > 1:
            self.backends.append(self.backends.pop(0))
            self._misses = 0

    def _record_root(self, relaxation: Relaxation, result: QPResult, bound: float) -> None:
        qp = relaxation.qp
        objective = qp.objective(result.x)
        rows, box = residuals(relaxation.primal_qp(BAND_MARGIN_K), result.x)
        stationarity = qp.p_diag * result.x + qp.q + qp.A.T @ result.y + result.y_bounds
        self.result.root_objective = objective
        self.result.root_duality_gap = objective - bound
        self.result.root_primal_residual = max(rows, box)
        self.result.root_dual_residual = float(np.max(np.abs(stationarity), initial=0.0))

    # -- probing -------------------------------------------------------------------------------
    def _probe(self, lo: Array, hi: Array) -> tuple[Array, Array] | None:
        """The box narrowed to the slices that may beat the incumbent; None if no slice may.

        Along each input i the box is cut into PROBE_SLICES slices. On a slice ``u_i in [a, b]``
        monotonicity gives ``T(lo with u_i = a) <= T(u) <= T(hi with u_i = b)``, which bounds the
        slack and the input cost from below; a slice whose bound reaches the incumbent's cost is
        dropped.
        """
        for _ in range(PROBE_ROUNDS):
            if not np.isfinite(self.incumbent.cost):
                return lo, hi
            narrowed = self._probe_once(lo, hi)
            if narrowed is None:
                return None
            lo, hi = narrowed
        return lo, hi

    def _probe_once(self, lo: Array, hi: Array) -> tuple[Array, Array] | None:
        p = self.problem
        st = p.settings
        n = p.n_steps
        k = PROBE_SLICES
        t = lo[:, None] + (hi - lo)[:, None] * np.linspace(0.0, 1.0, k + 1)[None, :]  # (S, k+1)
        high_pts = np.repeat(hi[None, None, :], n * (k + 1), axis=0).reshape(n, k + 1, n)
        low_pts = np.repeat(lo[None, None, :], n * (k + 1), axis=0).reshape(n, k + 1, n)
        for i in range(n):
            high_pts[i, :, i] = t[i]
            low_pts[i, :, i] = t[i]
        points = np.concatenate([high_pts.reshape(-1, n), low_pts.reshape(-1, n)])
        temperature = self.graph.forward(points)[0]
        self.incumbent.offer_batch(points, temperature)
        t_high = temperature[: n * (k + 1)].reshape(n, k + 1, n)
        t_low = temperature[n * (k + 1) :].reshape(n, k + 1, n)
        closest = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(np.abs(lo), np.abs(hi)))
        others = float(self._input_w @ closest**2) - self._input_w * closest**2  # (S,)
        a, b = t[:, :-1], t[:, 1:]
        own = np.where((a <= 0) & (b >= 0), 0.0, np.minimum(a * a, b * b))  # (S, k)
        slack = np.maximum(t_low[:, :-1, :] - p.upper_c, 0.0)
        if st.enforce_lower_bound:
            slack = np.maximum(slack, p.lower_c - t_high[:, 1:, :])
        slack_cost = (st.slack_weight * slack**2 + st.slack_linear_weight * slack) @ p.step_periods
        bound = others[:, None] + self._input_w[:, None] * own + slack_cost  # (S, k)
        keep = ~self._closed_array(bound)
        new_lo, new_hi = lo.copy(), hi.copy()
        dropped = np.ones_like(keep)
        for i in range(n):
            slices = np.flatnonzero(keep[i])
            if slices.size == 0:
                self._pruned_bound = min(self._pruned_bound, float(bound[i].min()))
                return None
            new_lo[i], new_hi[i] = a[i, slices[0]], b[i, slices[-1]]
            dropped[i, slices[0] : slices[-1] + 1] = False
        if dropped.any():
            self._pruned_bound = min(self._pruned_bound, float(bound[dropped].min()))
        return new_lo, new_hi

    def _closed_array(self, bound: Array) -> NDArray[np.bool_]:
        cost = self.incumbent.cost
        closed: NDArray[np.bool_] = bound >= cost - gap_tolerance(cost)
        return closed
