"""The rollout of one MPC problem as a graph of ReLU units, for the exact solver.

With the context fixed (``MPCProblem.stacks``) the horizon unrolls into one feed-forward graph
from the inputs u (S,) to the temperatures T (S,), with ``n_units`` ReLU units numbered in
evaluation order (step by step, layer by layer). For the networks ``ReluGraph.check`` accepts,
every pre-activation and T are **non-decreasing** in every input (so two corner rollouts bound
them on a box, and a unit of one sign at both corners is *stable* there), and given which units
are active the rollout is **affine** in u (``affine``). A leak or linear term,
``dT_s = linear_s @ x_s + sigma_s z_s - beta_s``, is allowed as long as no unit reaches a later
row with a negative coefficient (``check`` measures it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from models.control.mpc import MPCProblem

Array = NDArray[np.float64]

#: Unit states in an activation pattern.
INACTIVE, ACTIVE, RELAXED = 0, 1, -1
#: Relative negative coefficient of a unit on a later row above which ``check`` refuses.
EXACTNESS_TOLERANCE = 1e-9


@dataclass(frozen=True)
class _Layer:
    step: int
    first: int  # index of the layer's first unit
    a: Array  # (width, previous width) on the previous layer of the same step
    b: Array  # (width, n_features) on the step's features
    c: Array  # (width,)

    @property
    def width(self) -> int:
        return int(self.c.shape[0])


class ReluGraph:
    """The unrolled ReLU graph of ``problem``; see the module docstring.

    Attributes
    ----------
    n_units : number of ReLU units over the horizon
    unit_step : shape (n_units,), the step each unit belongs to
    """

    def __init__(self, problem: MPCProblem) -> None:
        self.problem = problem
        self.n_steps = problem.n_steps
        layers: list[_Layer] = []
        first = 0
        for s, stack in enumerate(problem.stacks):
            for a, b, c in zip(stack.a, stack.b, stack.c, strict=True):
                layers.append(_Layer(s, first, a, b, c))
                first += int(c.shape[0])
        self.layers = tuple(layers)
        self._layer_starts = np.array([la.first for la in layers] + [first], dtype=np.int64)
        self.n_units = first
        self.unit_step = np.concatenate(
            [np.zeros(0, dtype=np.int64)]
            + [np.full(layer.width, layer.step, dtype=np.int64) for layer in layers]
        )
        self._scale = np.array([st.output_scale_k for st in problem.stacks])
        self._beta = np.array([st.beta_k for st in problem.stacks])
        n_features = problem.expressions[0].shape[0]
        self._linear = [
            np.zeros(n_features) if st.linear is None else st.linear for st in problem.stacks
        ]
        #: indices into self.layers of each step's layers
        self._step_layers = [
            [i for i, la in enumerate(layers) if la.step == s] for s in range(self.n_steps)
        ]
        n = self.n_steps
        self._e0 = [e[:, 0] for e in problem.expressions]
        self._e_delta = [e[:, 1 : 1 + n] for e in problem.expressions]
        # features per unit of input u (heat q = p u)
        self._e_input = [e[:, 1 + n :] * problem.step_periods[None, :] for e in problem.expressions]
        # the same data laid out for the batched rollout, once: a small graph is evaluated many
        # times per problem, and looking the pieces up each time cost as much as the arithmetic
        self._e_delta_t = [np.ascontiguousarray(e.T) for e in self._e_delta]
        self._e_input_t = [np.ascontiguousarray(e.T) for e in self._e_input]
        # per step: the feature weights of all its layers side by side (one product per step),
        # and each layer's slice of them with its weights on the previous layer
        self._step_b = [
            np.ascontiguousarray(np.vstack([layers[i].b for i in idx]).T)
            if idx
            else np.zeros((n_features, 0))
            for idx in self._step_layers
        ]
        self._step_c = [
            np.concatenate([layers[i].c for i in idx]) if idx else np.zeros(0)
            for idx in self._step_layers
        ]
        self._step_plan = [
            [
                (la.first, la.first + la.width, la.first - layers[idx[0]].first,
                 np.ascontiguousarray(la.a.T))
                for la in (layers[i] for i in idx)
            ]
            for idx in self._step_layers
        ]  # fmt: skip

    @staticmethod
    def check(problem: MPCProblem) -> None:
        """Raise ValueError unless every step's model is convex and monotone along rollouts and
        every unit reaches later rows with non-negative coefficients only."""
        for step in problem.horizon.steps:
            if not step.model.rollout_convex:
                raise ValueError(
                    f"the exact solver needs 'mpc' networks (convex along rollouts); got "
                    f"{step.model.arch}-{step.model.variant}"
                )
        graph = ReluGraph(problem)
        temperature, pre, _ = graph.affine(np.full(graph.n_units, RELAXED, dtype=np.int64))
        z = slice(1 + graph.n_steps, None)
        on_units = np.concatenate([pre[:, z].ravel(), temperature[:, z].ravel()])
        scale = max(float(np.abs(on_units).max(initial=0.0)), 1e-300)
        if on_units.min(initial=0.0) < -EXACTNESS_TOLERANCE * scale:
            raise ValueError(
                "the exact solver needs every unit to reach later rows with non-negative "
                f"coefficients; one has {on_units.min():.3g} (a leak on lagged differences?)"
            )

    # -- numbers -------------------------------------------------------------------------------
    def forward(self, u_kwh: Array) -> tuple[Array, Array]:
        """Temperatures and pre-activations of a batch of input sequences.

        Parameters
        ----------
        u_kwh : shape (B, S), inputs per base period, kWh

        Returns
        -------
        temperature_c : shape (B, S), C (the true rollout, as ``MPCProblem.rollout``)
        pre : shape (B, n_units), pre-activation of every unit
        """
        u = np.atleast_2d(np.asarray(u_kwh, dtype=np.float64))
        batch = u.shape[0]
        delta = np.zeros((batch, self.n_steps))
        pre = np.empty((batch, self.n_units))
        for step in range(self.n_steps):
            x = self._e0[step][None, :] + delta @ self._e_delta_t[step]
            x = x + u @ self._e_input_t[step]
            delta[:, step] = x @ self._linear[step] - self._beta[step]
            plan = self._step_plan[step]
            if not plan:
                continue
            first_unit = plan[0][0]
            block = pre[:, first_unit : plan[-1][1]]
            # every layer's feature part at once; the layers then add their previous layer's part
            np.matmul(x, self._step_b[step], out=block)
            block += self._step_c[step]
            z: Array | None = None
            for first, end, offset, a_t in plan:
                value = block[:, offset : offset + end - first]
                if z is not None:
                    value += z @ a_t
                z = np.maximum(value, 0.0)
            if z is not None:
                delta[:, step] += self._scale[step] * z[:, 0]
        return self.problem.initial_temperature_c + np.cumsum(delta, axis=1), pre

    def pattern_on_box(self, pre_lo: Array, pre_hi: Array) -> NDArray[np.int64]:
        """Unit states on the box whose corners have pre-activations ``pre_lo``, ``pre_hi``.

        INACTIVE where the unit is <= 0 at the upper corner (so on the whole box), ACTIVE where it
        is >= 0 at the lower corner, RELAXED (unstable) otherwise.
        """
        return np.where(pre_hi <= 0.0, INACTIVE, np.where(pre_lo >= 0.0, ACTIVE, RELAXED))

    # -- affine forms ------------------------------------------------------------------------
    def affine(self, state: NDArray[np.int64]) -> tuple[Array, Array, NDArray[np.int64]]:
        """The rollout as affine expressions under an activation pattern.

        Units with state ACTIVE pass their pre-activation, INACTIVE ones give zero; each RELAXED
        unit's output becomes a free variable. Expressions are over the basis
        ``[1, u_0 .. u_{S-1}, z_0 .. z_{m-1}]`` (K = 1 + S + m), with z the outputs of the relaxed
        units in evaluation order.

        Returns
        -------
        temperature : shape (S, K), C
        pre : shape (n_units, K), every unit's pre-activation
        relaxed : shape (m,), the relaxed units
        """
        relaxed = np.flatnonzero(state == RELAXED)
        n = self.n_steps
        k = 1 + n + relaxed.size
        active = (state == ACTIVE).astype(np.float64)
        # the relaxed units of layer i: relaxed[first[i] : first[i + 1]]
        first = np.searchsorted(relaxed, self._layer_starts)
        inputs = np.zeros((n, k))
        inputs[:, 1 : 1 + n] = np.eye(n)
        delta = np.zeros((n, k))
        pre = np.empty((self.n_units, k))
        for step in range(n):
            x = self._e_delta[step] @ delta + self._e_input[step] @ inputs
            x[:, 0] += self._e0[step]
            delta[step] = self._linear[step] @ x
            delta[step, 0] -= self._beta[step]
            z = np.zeros((0, k))
            for i in self._step_layers[step]:
                layer = self.layers[i]
                end = layer.first + layer.width
                value = layer.a @ z + layer.b @ x
                value[:, 0] += layer.c
                pre[layer.first : end] = value
                z = value * active[layer.first : end, None]
                lo, hi = first[i], first[i + 1]
                if hi > lo:
                    rows = relaxed[lo:hi] - layer.first
                    z[rows] = 0.0
                    z[rows, 1 + n + np.arange(lo, hi)] = 1.0
            if z.shape[0]:
                delta[step] += self._scale[step] * z[0]
        temperature = np.cumsum(delta, axis=0)
        temperature[:, 0] += self.problem.initial_temperature_c
        return temperature, pre, relaxed
