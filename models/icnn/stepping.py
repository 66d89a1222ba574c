"""The one loop every rollout runs: features of a step from the room's history, then the step.

A horizon is a sequence of contiguous steps (``StepSpec``: start, length in base periods, the
feature schema of its model). :func:`run_steps` walks them: for step s it reads the room
temperatures its schema needs, ``T(t_j), T(t_{j-m}), ..``, builds the features with
``FeatureSchema.expressions`` and asks ``advance`` for the temperature change of the step. The
temperatures are affine expressions over a trailing basis axis of size K:

* numeric rollouts (validation, multi-step training in torch, the MPC's true rollout) use K = 1
  and an ``advance`` that evaluates the network;
* the MPC's exact solver uses the basis of its unknowns and an ``advance`` that returns the
  unknown of the step (``models.icnn.rollout.feature_expressions``).

Only arithmetic, slicing and concatenation are used, so numpy arrays and torch tensors (with
autograd) go through the same code; memory is O(B (H + F) K) for B rollouts, H periods of
history and F of forecast.

The temperatures live in a buffer indexed by base periods *back in time* from the end of the last
step: ``buffer[..., p, :]`` is T at that end minus p periods. The periods inside a step of several
base periods are never predicted; they hold copies of the step's end value and are never read (a
``Horizon`` refuses an order of steps that would read them).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.icnn import schema as sc
from models.icnn.schema import FeatureSchema
from models.timebase import BASE_PERIOD_S

Array = NDArray[np.float64]

#: advance(step, features (..., F, K)) -> temperature change of the step (..., K)
Advance = Callable[[int, Any], Any]


@dataclass(frozen=True)
class StepSpec:
    """One step: starts ``start_period`` base periods after t0, lasts ``periods``."""

    start_period: int
    periods: int
    schema: FeatureSchema

    @property
    def end_period(self) -> int:
        return self.start_period + self.periods


def uniform_specs(periods: int, schema: FeatureSchema, steps: int) -> tuple[StepSpec, ...]:
    """``steps`` contiguous steps of ``periods`` base periods each, from t0."""
    return tuple(StepSpec(s * periods, periods, schema) for s in range(steps))


def history_periods(specs: Sequence[StepSpec]) -> int:
    """Base periods of room temperature (and irradiance) history needed before t0."""
    need = [(s.schema.lags - 1) * s.periods - s.start_period for s in specs]
    return max(0, *need)


def check_order(specs: Sequence[StepSpec]) -> None:
    """Raise ValueError if the steps are not contiguous or a step reads an unpredicted period."""
    ends = {0}
    start = 0
    for s in specs:
        if s.start_period != start or s.periods < 1:
            raise ValueError(
                f"steps must be contiguous from t0: a step starts at period {s.start_period}, "
                f"expected {start}"
            )
        for i in range(s.schema.lags):
            j = s.start_period - i * s.periods
            if j > 0 and j not in ends:
                raise ValueError(
                    f"step starting at period {s.start_period} ({s.periods} periods) needs the "
                    f"room temperature at period {j}, which no step predicts; order the horizon "
                    "so that longer steps follow shorter ones"
                )
        ends.add(s.end_period)
        start = s.end_period


def known_columns(
    specs: Sequence[StepSpec],
    start_s: NDArray[np.int64],
    ambient_c: Array,
    solar_w_m2: Array,
    neighbor_c: Array,
) -> Array:
    """The known columns of every step, shape (B, S, 7) (``models.icnn.schema``).

    Parameters
    ----------
    start_s : shape (B,), UTC epoch seconds of t0
    ambient_c : shape (B, H + F + 1), ambient temperature at t0 - H .. t0 + F, C
    solar_w_m2 : shape (B, H + F), mean irradiance over the periods after t0 - H .. t0 + F - 1
    neighbor_c : shape (B,), the neighbouring room at t0, C
    with H = ``history_periods(specs)``.
    """
    h = history_periods(specs)
    cols = []
    for s in specs:
        j, m = s.start_period, s.periods
        solar = np.stack(
            [solar_w_m2[:, h + j - i * m : h + j - (i - 1) * m].mean(axis=1) for i in range(3)],
            axis=-1,
        )
        cols.append(
            sc.known_columns(
                (start_s + j * BASE_PERIOD_S).astype(np.float64),
                solar,
                ambient_c[:, h + j],
                neighbor_c,
            )
        )
    return np.stack(cols, axis=1)


def _concat(parts: Sequence[Any], axis: int) -> Any:
    if isinstance(parts[0], np.ndarray):
        return np.concatenate(parts, axis=axis)
    import torch

    return torch.cat(list(parts), dim=axis)


def _repeat_period(value: Any, times: int) -> Any:
    """``value`` (..., K) as (..., times, K)."""
    v = value[..., None, :]
    if isinstance(v, np.ndarray):
        return np.repeat(v, times, axis=-2)
    return v.expand(*v.shape[:-2], times, v.shape[-1])


def run_steps(
    specs: Sequence[StepSpec],
    known: Any,
    history: Any,
    heat: Any,
    advance: Advance,
) -> list[Any]:
    """Walk the steps; return T at the end of each step as expressions (..., K), C.

    Parameters
    ----------
    known : shape (..., S, 7), the known columns of every step
    history : shape (..., H + 1, K), room temperature at t0 - H .. t0 as expressions, C
    heat : shape (..., S, K), heat of every step as expressions, kWh
    advance : returns the temperature change of step s from its features (..., F, K)
    """
    h = history_periods(specs)
    if history.shape[-2] < h + 1:
        raise ValueError(f"history: expected {h + 1} periods, got {history.shape[-2]}")
    index = list(range(history.shape[-2] - 1, -1, -1))
    buffer = history[..., index, :]  # back in time from t0
    room0 = buffer[..., 0, :]
    ends = []
    for s, spec in enumerate(specs):
        m, lags = spec.periods, spec.schema.lags
        temperature = buffer[..., 0 : (lags - 1) * m + 1 : m, :]
        features = spec.schema.expressions(known[..., s, :], temperature, room0, heat[..., s, :])
        end = buffer[..., 0, :] + advance(s, features)
        ends.append(end)
        buffer = _concat([_repeat_period(end, m), buffer], axis=-2)
    return ends
