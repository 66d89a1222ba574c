"""Does the free response decay? The linearisation's spectral radius and a perturbed rollout.

With the inputs held, one step's Jacobian in the window ``(T_k, .., T_{k-lags+1})`` is a companion
matrix whose first row is ``dT_{k+1} / dT_{k-j}``; a spectral radius below one means a small
perturbation decays. The perturbed rollout repeats the measured-input rollout from measured states
with the whole history raised by ``delta_k``: the difference is the free response, and the halving
time the first time it stays at or below ``delta_k / 2``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from models.icnn import features as ft
from models.icnn.model import StepModel
from models.icnn.windows import RolloutSamples, simulate

Array = NDArray[np.float64]


def one_step_jacobian(
    model: StepModel, known: Array, temperatures_c: Array, room0_c: float, heat_kwh: float
) -> Array:
    """``d T_{k+1} / d T_{k-j}``, j = 0 .. lags - 1, at one state, shape (lags,).

    known : shape (7,), the known columns; temperatures_c : shape (lags,), T_k, T_{k-1}, .. C;
    room0_c : T at the start of the horizon (held, as in a rollout); heat_kwh : heat of the step
    """
    schema = model.schema
    lags = schema.lags
    basis = np.zeros((lags, lags + 1))
    basis[:, 0] = temperatures_c
    basis[np.arange(lags), 1 + np.arange(lags)] = 1.0
    room0 = np.zeros(lags + 1)
    room0[0] = room0_c
    heat = np.zeros(lags + 1)
    heat[0] = heat_kwh
    expr = schema.expressions(np.asarray(known, dtype=np.float64), basis, room0, heat)
    _, grad = model.affine_stack(expr[:, 0]).value_and_gradient(expr[:, 0])
    row: Array = grad @ expr[:, 1:]
    row[0] += 1.0
    return row


def spectral_radius(first_row: Array) -> float:
    """Largest |eigenvalue| of the companion matrix with ``first_row`` (shape (n,))."""
    n = first_row.size
    companion = np.zeros((n, n))
    companion[0] = first_row
    companion[np.arange(1, n), np.arange(n - 1)] = 1.0
    return float(np.abs(np.linalg.eigvals(companion)).max())


def spectral_radii(model: StepModel, samples: RolloutSamples, rows: NDArray[np.int64]) -> Array:
    """The linearisation's spectral radius at the measured states of ``rows``, shape (n,)."""
    m = ft.periods_of(samples.step_minutes)
    h = samples.history_c.shape[1] - 1
    lags = model.schema.lags
    out = np.zeros(len(rows))
    for i, r in enumerate(rows):
        temps = samples.history_c[r, h - m * np.arange(lags)]
        row = one_step_jacobian(
            model, samples.known[r, 0], temps, float(temps[0]), float(samples.heat_kwh[r, 0])
        )
        out[i] = spectral_radius(row)
    return out


@dataclass(frozen=True)
class PerturbationResponse:
    """The free response to raising the history by ``delta_k``, from N measured states.

    gap_k : shape (N, K), perturbed minus unperturbed rollout at every step end, K
    halving_h : shape (N,), first time after which |gap| stays <= delta_k / 2, h (inf: never
        within the rollout)
    """

    delta_k: float
    gap_k: Array
    halving_h: Array


def perturbation_response(
    model: StepModel, samples: RolloutSamples, rows: NDArray[np.int64], delta_k: float = 5.0
) -> PerturbationResponse:
    """Roll out ``samples`` rows twice, the second time with the history raised by delta_k."""
    chosen = samples.subset(rows)
    base = simulate(chosen, model.predict)
    raised = RolloutSamples(
        chosen.step_minutes,
        chosen.steps,
        chosen.schema,
        chosen.start_index,
        chosen.known,
        chosen.history_c + delta_k,
        chosen.heat_kwh,
        chosen.target_c,
        chosen.n_candidates,
        0,
    )
    with np.errstate(over="ignore", invalid="ignore"):
        gap = simulate(raised, model.predict) - base
        above = ~(np.abs(gap) <= 0.5 * delta_k)  # NaN counts as above
    hours = samples.step_minutes / 60.0
    k = above.shape[1]
    # steps up to and including the last one above half (0: none)
    last_above = np.where(above.any(axis=1), k - np.argmax(above[:, ::-1], axis=1), 0)
    halving = np.where(last_above >= k, np.inf, (last_above + 1) * hours)
    return PerturbationResponse(delta_k, gap, halving.astype(np.float64))
