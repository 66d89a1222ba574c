"""The leak forms: convex along rollouts, with a restoring force, and stable by construction.

One step is

    T_{k+1} = T_k - a (T_k - T_amb,k) - b (T_k - T_nb,0) - sum_tau c_tau (T_k - M_tau,k)
              + f(y_k, context_k),

with ``a, b, c_tau >= 0``, ``a + b + sum c_tau < 1``, ``T_nb,0`` the neighbour at the start of
the horizon, ``M_tau,k`` the mass temperatures of ``levels-mass`` and ``f`` a PICNN with
``Wz, Wy >= 0`` and non-negative gates over the lagged-level convex inputs. Guarantees: every
T_{k+1} is convex and non-decreasing in the heat sequence and the initial temperatures, and
every ReLU output reaches later steps through non-negative coefficients only, so the MPC's
epigraph QP stays exact. Variants "stable" and "mass" have sigmoid gates and keep
``S(f) <= slope_cap * (a + b)``, where ``S(f) = sigma * v_{L+1}``, ``v_{i+1} = Wz_i v_i + Wy_i d``
and ``d_p = 1 / std_p`` on the temperature features (0 on the heat) bounds
``sum_j df/dT_{k-j}``; their free response contracts by ``1 - (1 - slope_cap)(a + b)`` per step
from every state. "leak" has ReLU gates and no cap. The leak is a fixed linear row over the
features (``linear_row``): ``dT = linear_row @ x + f(x)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from models.errors import ArtifactError
from models.icnn.schema import FeatureSchema, mass_feature_names

Array = NDArray[np.float64]

#: the stable variants' default cap on f's temperature slope, as a share of a + b
DEFAULT_SLOPE_CAP = 0.5


def leak_targets(schema: FeatureSchema) -> tuple[str, ...]:
    """What the room leaks towards: ambient and neighbour, and the mass means of the schema."""
    if schema.name == "paper":
        raise ArtifactError("the leak forms need a levels schema, not 'paper'")
    masses = tuple(n.removesuffix("_minus_ambient") for n in mass_feature_names())
    return ("ambient", "neighbor", *(masses if schema.mass_weights else ()))


@dataclass(frozen=True)
class Leak:
    """Leak coefficients (a, b, c_tau ...) per step, and the cap on f's temperature slope.

    coefficients : shape (n,), one per ``leak_targets(schema)``, each >= 0, sum < 1
    slope_cap : None (no cap, variant "leak"), or the share of ``a + b`` that f's temperature
        slope may reach, in [0, 1)
    """

    coefficients: Array
    slope_cap: float | None = None

    def __post_init__(self) -> None:
        c = np.asarray(self.coefficients, dtype=np.float64)
        if c.ndim != 1 or c.size < 2 or not np.all(np.isfinite(c)):
            raise ArtifactError(f"leak coefficients: expected finite values, got {c!r}")
        if np.any(c < 0) or not c.sum() < 1.0:
            raise ArtifactError(f"leak coefficients must be >= 0 and sum below 1, got {c.tolist()}")
        if self.slope_cap is not None and not 0.0 <= self.slope_cap < 1.0:
            raise ArtifactError(f"leak slope_cap must be in [0, 1), got {self.slope_cap}")

    @property
    def restoring(self) -> float:
        """a + b: the share of a deviation of T removed per step by the known temperatures."""
        return float(self.coefficients[0] + self.coefficients[1])

    def linear_row(self, schema: FeatureSchema) -> Array:
        """The leak as a row over the features: dT gets ``linear_row @ x``, shape (F,)."""
        basis = leak_basis(schema)
        if basis.shape[0] != self.coefficients.size:
            raise ArtifactError(
                f"leak: schema {schema.name!r} needs {basis.shape[0]} coefficients "
                f"({', '.join(leak_targets(schema))}), got {self.coefficients.size}"
            )
        row: Array = self.coefficients @ basis
        return row


def leak_basis(schema: FeatureSchema) -> Array:
    """Row of each leak target over the features, shape (n_targets, F): dT gets
    ``coefficients @ leak_basis``. Ambient: ``-(T_k - T_amb)``; neighbour: ``-(T_k - T_nb0)``;
    a mass mean: ``-(T_k - M) = -((T_k - T_amb) - (M - T_amb))``."""
    targets = leak_targets(schema)
    basis = np.zeros((len(targets), schema.n_features))
    room = schema.index("room_minus_ambient")
    basis[0, room] = -1.0
    basis[1, schema.index("room_minus_neighbor0")] = -1.0
    for k, name in enumerate(mass_feature_names()[: len(targets) - 2]):
        basis[2 + k, room] = -1.0
        basis[2 + k, schema.index(name)] = 1.0
    return basis


def temperature_columns(convex_index: tuple[int, ...], schema: FeatureSchema) -> list[int]:
    """Positions among the convex inputs y of the temperature features (slope-capped)."""
    temperature = set(schema.temperature_features)
    return [p for p, f in enumerate(convex_index) if f in temperature]


def temperature_slope_bound(
    wz: tuple[Array, ...],
    wy: tuple[Array, ...],
    convex_index: tuple[int, ...],
    input_std: Array,
    schema: FeatureSchema,
    output_scale_k: float,
) -> float:
    """Upper bound on ``sum_j df/dT_{k-j}`` over every state and context, K/K (module docstring).

    Valid for non-negative ``wz``, ``wy`` and gates in [0, 1]; ``wy[i]`` has shape
    (n_{i+1}, n_y) over the convex inputs ``convex_index`` (positions in the feature vector).
    """
    d = np.zeros(len(convex_index))
    for p in temperature_columns(convex_index, schema):
        d[p] = 1.0 / input_std[convex_index[p]]
    v = np.zeros(0)
    for a, b in zip(wz, wy, strict=True):
        v = a @ v + b @ d
    return float(output_scale_k * v[0])
