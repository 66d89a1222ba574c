"""Feature schemas: which inputs a step model reads, and how they follow from the room's history.

At the start t_j of a step of ``m`` base periods a schema turns the known quantities and the room
temperatures ``T(t_j), T(t_{j-m}), ..`` into the feature vector of a step model. Temperatures,
the step's heat and ``T(t_0)`` may be affine expressions over a trailing basis axis of size K
(column 0 the constant; K = 1 is a plain evaluation), and the code takes numpy arrays and torch
tensors alike (arithmetic, indexing and ``stack`` only).

``paper`` (eq. 9, ``models.icnn.features``): lagged *differences*, each convex feature
non-decreasing in the predicted changes. ``levels`` and ``levels-mass`` (the leak forms): lagged
*levels* ``T_{k-j} - T_amb,k`` and ``T_k - T_nb,0``; ``levels-mass`` adds mass temperatures
``M_tau,k - T_amb,k``, each ``M_tau,k`` a normalised exponentially weighted mean of past room
temperatures (``kappa >= 0``, ``sum kappa = 1``). Every convex feature is a constant plus a
non-negative combination of room temperatures; the ambient temperature is context.

Known quantities, the columns of ``known`` (shape (..., 7), :func:`known_columns`): solar_k,
solar_k1, solar_k2 (W/m2, mean over the step and the two before), time_sin, time_cos (UTC time
of day), ambient_c (T_amb at t_j, C), neighbor0_c (the neighbour at t_0, C).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from models.errors import ArtifactError
from models.icnn.features import CONVEX_FEATURES, FEATURE_NAMES

Array = NDArray[np.float64]
SchemaName = Literal["paper", "levels", "levels-mass"]
SCHEMA_NAMES: tuple[SchemaName, ...] = ("paper", "levels", "levels-mass")

SECONDS_PER_DAY = 86400.0
KNOWN_NAMES: tuple[str, ...] = (
    "solar_k",
    "solar_k1",
    "solar_k2",
    "time_sin",
    "time_cos",
    "ambient_c",
    "neighbor0_c",
)
#: Time constants of the mass temperatures of ``levels-mass``, hours, and the window each
#: weighted mean spans (a multiple of the longest time constant; the weights are cut there and
#: renormalised).
MASS_TIME_CONSTANTS_H: tuple[float, ...] = (3.0, 12.0)
MASS_WINDOW_H = 36.0


# -- array helpers that work on numpy arrays and torch tensors -------------------------------------
def _stack(parts: Sequence[Any], axis: int) -> Any:
    first = parts[0]
    if isinstance(first, np.ndarray):
        return np.stack(parts, axis=axis)
    import torch  # only a torch caller gets here; the controller never imports torch

    return torch.stack(list(parts), dim=axis)


def as_like(values: Array, ref: Any) -> Any:
    """``values`` (numpy) as an array of the kind, dtype and device of ``ref``."""
    if isinstance(ref, np.ndarray):
        return np.asarray(values, dtype=ref.dtype)
    import torch

    return torch.as_tensor(values, dtype=ref.dtype, device=ref.device)


def _constant(values: Any, like: Any) -> Any:
    """Known ``values`` (...,) as an expression shaped like ``like`` (..., K): column 0 only."""
    out = like * 0.0
    out[..., 0] = values
    return out


# -- the schemas -----------------------------------------------------------------------------------
def mass_weights(step_minutes: int) -> Array:
    """kappa of every mass temperature, shape (n_tau, lags): exponential, normalised to 1."""
    lags = mass_lags(step_minutes)
    age_h = np.arange(lags) * step_minutes / 60.0
    w = np.exp(-age_h[None, :] / np.asarray(MASS_TIME_CONSTANTS_H)[:, None])
    weights: Array = w / w.sum(axis=1, keepdims=True)
    return weights


def mass_lags(step_minutes: int) -> int:
    """Temperatures one mass mean reads: the window of MASS_WINDOW_H in model steps, at least 4."""
    return max(4, math.ceil(MASS_WINDOW_H * 60.0 / step_minutes) + 1)


@dataclass(frozen=True)
class FeatureSchema:
    """Names and convex / context split of one feature set, and how to compute it.

    name : "paper", "levels" or "levels-mass"
    names : feature names in order; convex : the names of the convex inputs y (a PICNN's
    context is the rest); lags : room temperatures T(t_j) .. T(t_{j-(lags-1) m}) the features read
    mass_weights : kappa of each mass temperature over the lags (``levels-mass`` only)
    """

    name: SchemaName
    names: tuple[str, ...]
    convex: tuple[str, ...]
    lags: int
    mass_weights: tuple[tuple[float, ...], ...] = ()

    @property
    def n_features(self) -> int:
        return len(self.names)

    @property
    def convex_index(self) -> tuple[int, ...]:
        return tuple(self.names.index(n) for n in self.convex)

    @property
    def context_index(self) -> tuple[int, ...]:
        return tuple(i for i, n in enumerate(self.names) if n not in self.convex)

    def index(self, name: str) -> int:
        return self.names.index(name)

    @property
    def temperature_features(self) -> tuple[int, ...]:
        """Convex features that are a room temperature level minus a known value (levels
        schemas): each has coefficients on the room temperatures that sum to exactly 1."""
        if self.name == "paper":
            return ()
        return tuple(i for i in self.convex_index if self.names[i] != "heat_energy")

    def expressions(self, known: Any, temperature: Any, room0: Any, heat_energy: Any) -> Any:
        """Features as affine expressions, shape (..., n_features, K).

        Parameters
        ----------
        known : shape (..., 7), the known columns (module docstring), numbers
        temperature : shape (..., lags, K), T(t_j), T(t_{j-m}), .. as expressions, C
        room0 : shape (..., K), T(t_0) (the start of the horizon) as an expression, C
        heat_energy : shape (..., K), heat over the step, kWh, as an expression
        """
        if temperature.shape[-2] != self.lags:
            raise ValueError(
                f"schema {self.name!r}: expected {self.lags} temperatures, "
                f"got {temperature.shape[-2]}"
            )
        like = heat_energy

        def const(k: int) -> Any:
            return _constant(known[..., k], like)

        context = [const(0), const(1), const(2), const(3), const(4)]
        t = [temperature[..., i, :] for i in range(self.lags)]
        if self.name == "paper":
            cols = [
                *context,
                room0 - const(6),
                t[0] - const(5),
                t[0] - t[1],
                t[1] - t[2],
                t[2] - t[3],
                heat_energy,
            ]
            return _stack(cols, -2)
        ambient = const(5)
        cols = [*context, ambient, *(t[i] - ambient for i in range(4))]
        if self.mass_weights:
            kappa = as_like(np.array(self.mass_weights), like)
            for row in range(kappa.shape[0]):
                mass = (temperature * kappa[row][:, None]).sum(axis=-2)
                cols.append(mass - ambient)
        cols += [t[0] - const(6), heat_energy]
        return _stack(cols, -2)


PAPER = FeatureSchema(
    name="paper",
    names=FEATURE_NAMES,  # the paper's features are defined once, in models.icnn.features
    convex=CONVEX_FEATURES,
    lags=4,
)

_LEVEL_CONTEXT = ("solar_k", "solar_k1", "solar_k2", "time_sin", "time_cos", "ambient_c")
_LEVEL_LAGS = (
    "room_minus_ambient",
    "lag1_minus_ambient",
    "lag2_minus_ambient",
    "lag3_minus_ambient",
)
_LEVEL_TAIL = ("room_minus_neighbor0", "heat_energy")

LEVELS = FeatureSchema(
    name="levels",
    names=(*_LEVEL_CONTEXT, *_LEVEL_LAGS, *_LEVEL_TAIL),
    convex=(*_LEVEL_LAGS, *_LEVEL_TAIL),
    lags=4,
)


def mass_feature_names() -> tuple[str, ...]:
    return tuple(f"mass_{tau:g}h_minus_ambient" for tau in MASS_TIME_CONSTANTS_H)


@lru_cache(maxsize=64)
def levels_mass(step_minutes: int) -> FeatureSchema:
    """The ``levels-mass`` schema of a model of ``step_minutes`` (its window is in hours); one
    shared, immutable instance per value."""
    kappa = mass_weights(int(step_minutes))
    names = (*_LEVEL_CONTEXT, *_LEVEL_LAGS, *mass_feature_names(), *_LEVEL_TAIL)
    return FeatureSchema(
        name="levels-mass",
        names=names,
        convex=(*_LEVEL_LAGS, *mass_feature_names(), *_LEVEL_TAIL),
        lags=mass_lags(int(step_minutes)),
        mass_weights=tuple(tuple(float(v) for v in row) for row in kappa),
    )


def schema_for(name: str, step_minutes: int) -> FeatureSchema:
    """The schema called ``name`` for a model of ``step_minutes``; ArtifactError if unknown."""
    if name == "paper":
        return PAPER
    if name == "levels":
        return LEVELS
    if name == "levels-mass":
        return levels_mass(step_minutes)
    raise ArtifactError(f"unknown feature schema {name!r}; expected one of {SCHEMA_NAMES}")


# -- known columns ---------------------------------------------------------------------------------
def time_of_day(time_s: Array) -> tuple[Array, Array]:
    """(sin, cos) of the UTC time of day for epoch seconds of any shape."""
    phase = 2.0 * np.pi * np.mod(np.asarray(time_s, dtype=np.float64), SECONDS_PER_DAY)
    phase /= SECONDS_PER_DAY
    return np.sin(phase), np.cos(phase)


def known_columns(time_s: Array, solar_w_m2: Array, ambient_c: Array, neighbor0_c: Array) -> Array:
    """The known columns (..., 7) from step-start times (...,) s, irradiance means (..., 3)
    W/m2, the ambient temperature at the step start (...,) C and the neighbour at t_0 (...,) C."""
    sin, cos = time_of_day(time_s)
    return np.concatenate(
        [
            np.asarray(solar_w_m2, dtype=np.float64),
            sin[..., None],
            cos[..., None],
            np.asarray(ambient_c, dtype=np.float64)[..., None],
            np.asarray(neighbor0_c, dtype=np.float64)[..., None],
        ],
        axis=-1,
    )
