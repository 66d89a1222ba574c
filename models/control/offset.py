"""Offset-free planning: an output disturbance estimated from the model's recent errors.

A model that is biased on the room it runs on (heat it does not know of, panels stronger or
weaker than it learned) plans against a room that is not there. The correction measures the
bias as the mean error of the recent one-step predictions (the first step of every plan whose
first move was applied, measured at that step's end) and plans with it:

- ``constant``: every step's prediction is raised by the error ``d`` (K), the output
  disturbance of dynamic matrix control;
- ``integrating``: step k's by ``d`` times its length in base periods (an input disturbance of
  ``d`` per 20 minutes that the model's slow room would integrate), at most ``max_abs_k``.

A constant per step added to the rollout keeps it convex and monotone in the inputs: the problem
is the same problem with its comfort bounds moved by the offset (:func:`shift_band`), so every
solver, the exact one included, solves it as before.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from models.errors import ConfigError
from models.timebase import BASE_PERIOD_S

Array = NDArray[np.float64]
OffsetForm = Literal["constant", "integrating"]
OFFSET_FORMS: tuple[OffsetForm, ...] = ("constant", "integrating")


@dataclass(frozen=True)
class OneStepPrediction:
    """What a plan predicted for the end of its first step, without any offset.

    time_s : that step's end (UTC epoch seconds, on the 20-minute grid); room_temperature_c : C
    """

    time_s: int
    room_temperature_c: float


@dataclass(frozen=True)
class OffsetCorrection:
    """The estimator and how it shapes the offset over the horizon.

    form : see the module docstring; window_s : predictions whose step ended in the last
    ``window_s`` seconds count; min_samples : fewer measured errors give no offset;
    max_abs_k : every offset is clamped to +-this, K.
    """

    form: OffsetForm = "constant"
    window_s: int = 3 * 3600
    min_samples: int = 3
    max_abs_k: float = 2.0

    def __post_init__(self) -> None:
        if self.form not in OFFSET_FORMS:
            raise ConfigError(f"offset correction: form must be one of {OFFSET_FORMS}, got "
                              f"{self.form!r}")
        if not (BASE_PERIOD_S <= self.window_s <= 86400 and 1 <= self.min_samples
                and math.isfinite(self.max_abs_k) and 0.0 < self.max_abs_k <= 5.0):
            raise ConfigError("offset correction: need a window of 20 min to 24 h, at least "
                              "one sample and a clamp in (0, 5] K, got "
                              f"{self.window_s}, {self.min_samples}, {self.max_abs_k}")

    def disturbance_k(self, now_s: int, predictions: Iterable[OneStepPrediction],
                      measured_c: Mapping[int, float]) -> tuple[float, int]:
        """(mean error measured - predicted in K, clamped; how many errors it averages) of the
        predictions whose time lies in ``(now_s - window_s, now_s]`` and is measured (finite) in
        ``measured_c`` (grid instant -> C). (0.0, n) with fewer than ``min_samples``."""
        errors = [measured_c[p.time_s] - p.room_temperature_c for p in predictions
                  if now_s - self.window_s < p.time_s <= now_s
                  and math.isfinite(measured_c.get(p.time_s, math.nan))
                  and math.isfinite(p.room_temperature_c)]
        if len(errors) < self.min_samples:
            return 0.0, len(errors)
        mean = float(np.mean(errors))
        return float(np.clip(mean, -self.max_abs_k, self.max_abs_k)), len(errors)

    def per_step_k(self, disturbance_k: float, end_offsets_s: ArrayLike) -> Array:
        """The offset of every step, shape (S,), K, for steps ending ``end_offsets_s`` (S,)
        seconds after the cycle's instant."""
        ends = np.asarray(end_offsets_s, dtype=np.float64)
        if self.form == "constant":
            return np.full(ends.shape, disturbance_k)
        periods = ends / BASE_PERIOD_S
        offset: Array = np.clip(disturbance_k * periods, -self.max_abs_k, self.max_abs_k)
        return offset


def shift_band(lower_c: Array, upper_c: Array, offset_k: Array) -> tuple[Array, Array]:
    """The bounds on the model's own prediction ``T`` that keep ``T + offset_k`` inside
    ``[lower_c, upper_c]`` (all shape (S,), C or K)."""
    return lower_c - offset_k, upper_c - offset_k
