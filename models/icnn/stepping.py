"""The one loop every rollout runs: features of a step from the room's history, then the step.

:func:`run_steps` walks a horizon of contiguous steps (``StepSpec``: start, length in base
periods, feature schema): for each it reads the room temperatures its schema needs, builds the
features (``FeatureSchema.expressions``) and asks ``advance`` for the step's temperature change.
Temperatures are affine expressions over a trailing basis axis of size K: K = 1 for numeric
rollouts (validation, torch training, the MPC's true rollout), the basis of the unknowns for the
exact solver. numpy arrays and torch tensors go through the same code; memory is O(B (H + F) K).

The temperatures live in a buffer indexed by base periods back from the end of the last step;
the periods inside a step of several base periods hold copies of its end value and are never
read (a ``Horizon`` refuses an order of steps that would read them).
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

    start_s : shape (B,), UTC epoch seconds of t0; ambient_c : shape (B, H + F + 1), C, at
    t0 - H .. t0 + F; solar_w_m2 : shape (B, H + F), W/m2, mean over the periods after
    t0 - H .. t0 + F - 1; neighbor_c : shape (B,), C, at t0; H = ``history_periods(specs)``.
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

    known : shape (..., S, 7); history : shape (..., H + 1, K), room temperature at
    t0 - H .. t0, C; heat : shape (..., S, K), kWh; advance : the temperature change of step s
    from its features (..., F, K).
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
