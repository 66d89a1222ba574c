"""A rollout as affine functions of the networks' outputs and the heat: what the QP needs.

The exact solver's variables are the heat of each step and the ReLU outputs of every layer.
Step r's change is ``dT_r = linear_r @ x_r + sigma_r w_r - beta_r`` (``w_r`` the output unit,
``linear_r`` the leak row or a linear model's row, none for the paper's networks) with features
``x_r`` affine in the earlier changes and the heat (``rollout.feature_expressions``).
Substituting step by step writes every feature and every temperature as an affine function of
``(1, w_0 .. w_{S-1}, q_0 .. q_{S-1})``.

The epigraph relaxation ``z >= a z' + b x + c, z >= 0`` is exact when every auxiliary reaches
every later pre-activation and every upper comfort row through non-negative coefficients only
(design note, fact 1): ``a >= 0`` and ``b @ features_w >= 0`` for the networks, and
``temperature_w >= 0``. The paper's networks meet it through non-negative feature coefficients on
the dT_r; the leak forms through lagged levels, which are non-negative in the temperatures, which
are non-negative in the ``w_r`` (a leak gain ``1 - a - b - sum c`` is positive).
:func:`exactness_violation` measures it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from models.icnn.network import AffineStack

Array = NDArray[np.float64]


@dataclass(frozen=True)
class OutputBasis:
    """Features and temperatures of S steps over (1, w, q).

    features_const : (S, F); features_w, features_q : (S, F, S), per K and per kWh
    temperature_const : (S,), C; temperature_w, temperature_q : (S, S), at the end of each step
    has_output : (S,), False for a step of a linear model (no w)
    """

    features_const: Array
    features_w: Array
    features_q: Array
    temperature_const: Array
    temperature_w: Array
    temperature_q: Array
    has_output: NDArray[np.bool_]


def output_basis(
    expressions: Array, stacks: Sequence[AffineStack], initial_temperature_c: float
) -> OutputBasis:
    """Substitute the changes: ``expressions`` (S, F, 1 + 2 S) from ``feature_expressions``."""
    n = len(stacks)
    f = expressions.shape[1]
    if expressions.shape != (n, f, 1 + 2 * n):
        raise ValueError(
            f"expressions: expected shape ({n}, F, {1 + 2 * n}), got {expressions.shape}"
        )
    c0 = expressions[:, :, 0]
    d_delta = expressions[:, :, 1 : 1 + n]
    d_heat = expressions[:, :, 1 + n :]
    # dT_r = alpha_r + dw[r] @ w + dq[r] @ q
    alpha = np.zeros(n)
    dw = np.zeros((n, n))
    dq = np.zeros((n, n))
    fc = np.zeros((n, f))
    fw = np.zeros((n, f, n))
    fq = np.zeros((n, f, n))
    has = np.array([bool(st.a) for st in stacks])
    for r, st in enumerate(stacks):
        fc[r] = c0[r] + d_delta[r] @ alpha
        fw[r] = d_delta[r] @ dw
        fq[r] = d_delta[r] @ dq + d_heat[r]
        lin = np.zeros(f) if st.linear is None else st.linear
        alpha[r] = lin @ fc[r] - st.beta_k
        dw[r] = lin @ fw[r]
        dq[r] = lin @ fq[r]
        if has[r]:
            dw[r, r] += st.output_scale_k
    return OutputBasis(
        features_const=fc,
        features_w=fw,
        features_q=fq,
        temperature_const=initial_temperature_c + np.cumsum(alpha),
        temperature_w=np.cumsum(dw, axis=0),
        temperature_q=np.cumsum(dq, axis=0),
        has_output=has,
    )


def exactness_violation(basis: OutputBasis, stacks: Sequence[AffineStack]) -> float:
    """The most negative coefficient by which an auxiliary reaches a later row, as a positive
    number relative to the largest coefficient (0 when the epigraph QP is exact)."""
    worst = 0.0
    scale = 0.0
    out = basis.has_output.astype(np.float64)
    for s, st in enumerate(stacks):
        for a, b in zip(st.a, st.b, strict=True):
            on_w = (b @ basis.features_w[s]) * out[None, :]
            for p in (on_w, a):
                worst = max(worst, float(-p.min(initial=0.0)))
                scale = max(scale, float(np.abs(p).max(initial=0.0)))
    tw = basis.temperature_w * out[None, :]
    worst = max(worst, float(-tw.min(initial=0.0)))
    scale = max(scale, float(np.abs(tw).max(initial=0.0)), 1e-300)
    return worst / scale
