"""The physics-informed linear baseline: an ARX model fitted by sign-constrained least squares.

After Bünning et al. (Applied Energy 310, 2022, 118491), on the ``levels-mass`` features:

    dT = sum_t w_t (X_t - T_k) + theta_q q_k + theta_s . solar_k + theta_c . (sin, cos) + c

with ``X_t`` in (T_amb,k, T_nb,0, T_{k-1}, T_{k-2}, T_{k-3}, M_3h,k, M_12h,k). Constraints:
``w_t >= 0``, ``theta_q >= 0``, ``theta_s >= 0``, ``sum_t w_t <= 1`` and
``w_amb + w_nb >= MIN_RESTORING``, so the free response contracts by ``1 - w_amb - w_nb`` per
window at every state; only temperature differences enter (a room at the temperature of all
around it, without gains, stays there); time of day and intercept are free. The fit is the exact
constrained least-squares optimum (Clarabel). Linear, so the MPC's QP needs no relaxation.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from models.errors import ArtifactError
from models.icnn import windows
from models.icnn.features import BaseGrid
from models.icnn.network import AffineStack
from models.icnn.schema import FeatureSchema, levels_mass, mass_feature_names

Array = NDArray[np.float64]

#: the smallest w_amb + w_nb per step: the free response decays at least this fast per window
MIN_RESTORING = 1e-4

#: the pull terms: name -> the feature holding X_t - T_amb (None: T_amb itself)
PULL_TERMS: tuple[str, ...] = (
    "ambient",
    "neighbor",
    "lag1",
    "lag2",
    "lag3",
    *(n.removesuffix("_minus_ambient") for n in mass_feature_names()),
)
INPUT_TERMS: tuple[str, ...] = ("heat_energy", "solar_k", "solar_k1", "solar_k2")
FREE_TERMS: tuple[str, ...] = ("time_sin", "time_cos", "intercept")
TERMS: tuple[str, ...] = (*PULL_TERMS, *INPUT_TERMS, *FREE_TERMS)


def design_rows(schema: FeatureSchema) -> tuple[Array, Array]:
    """Each term's coefficient row over the features and its constant, (n_terms, F), (n_terms,).

    ``dT = theta @ (rows @ x + const)``: the pull towards X_t is ``(X_t - T_amb) - (T_k -
    T_amb)``, the neighbour's ``-(T_k - T_nb0)``.
    """
    rows = np.zeros((len(TERMS), schema.n_features))
    const = np.zeros(len(TERMS))
    room = schema.index("room_minus_ambient")
    lag_features = {
        "lag1": "lag1_minus_ambient",
        "lag2": "lag2_minus_ambient",
        "lag3": "lag3_minus_ambient",
    }
    lag_features.update({n.removesuffix("_minus_ambient"): n for n in mass_feature_names()})
    for i, term in enumerate(TERMS):
        if term == "ambient":
            rows[i, room] = -1.0
        elif term == "neighbor":
            rows[i, schema.index("room_minus_neighbor0")] = -1.0
        elif term in lag_features:
            rows[i, schema.index(lag_features[term])] = 1.0
            rows[i, room] = -1.0
        elif term == "intercept":
            const[i] = 1.0
        else:
            rows[i, schema.index(term)] = 1.0
    return rows, const


@dataclass(frozen=True)
class ArxModel:
    """The fitted linear model of one sampling time; ``coefficients`` in the order of TERMS."""

    step_minutes: int
    coefficients: Array

    def __post_init__(self) -> None:
        c = np.asarray(self.coefficients, dtype=np.float64)
        if c.shape != (len(TERMS),) or not np.all(np.isfinite(c)):
            raise ArtifactError(
                f"armax coefficients: expected {len(TERMS)} finite values, got shape {c.shape}"
            )
        pulls = c[: len(PULL_TERMS)]
        inputs = c[len(PULL_TERMS) : len(PULL_TERMS) + len(INPUT_TERMS)]
        tol = 1e-9
        if np.any(pulls < -tol) or np.any(inputs < -tol):
            raise ArtifactError("armax coefficients: pulls, heat and solar must be >= 0")
        if pulls.sum() > 1.0 + tol or pulls[0] + pulls[1] < MIN_RESTORING * (1.0 - 1e-6):
            raise ArtifactError(
                f"armax coefficients: need sum of pulls <= 1 and ambient + neighbour >= "
                f"{MIN_RESTORING} for a stable free response, got {pulls.sum():.6g} and "
                f"{pulls[0] + pulls[1]:.6g}"
            )

    # -- the StepModel interface ---------------------------------------------------------------
    arch = "armax"
    variant = "physics"

    @property
    def name(self) -> str:
        return "armax"

    @property
    def schema(self) -> FeatureSchema:
        return levels_mass(self.step_minutes)

    @property
    def rollout_convex(self) -> bool:
        """A linear model is convex (and concave) along rollouts."""
        return True

    @property
    def stable_by_construction(self) -> bool:
        return True

    @property
    def n_features(self) -> int:
        return self.schema.n_features

    def terms(self) -> dict[str, float]:
        return {t: float(v) for t, v in zip(TERMS, self.coefficients, strict=True)}

    def linear_form(self) -> tuple[Array, float]:
        """(row (F,), constant K): ``dT = row @ x + constant``."""
        rows, const = design_rows(self.schema)
        return self.coefficients @ rows, float(self.coefficients @ const)

    def predict(self, features: Array) -> Array:
        """dT in K over one step for ``features`` (batch, F); returns (batch,)."""
        x = np.asarray(features, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.n_features:
            raise ValueError(
                f"expected features of shape (batch, {self.n_features}), got {x.shape}"
            )
        row, const = self.linear_form()
        out: Array = x @ row + const
        return out

    def affine_stack(self, context_features: Array) -> AffineStack:
        """The model as a stack without layers: ``dT = linear @ x - beta_k``."""
        if np.asarray(context_features).shape != (self.n_features,):
            raise ValueError(
                f"expected context features of shape ({self.n_features},), "
                f"got {np.asarray(context_features).shape}"
            )
        row, const = self.linear_form()
        return AffineStack(a=(), b=(), c=(), output_scale_k=1.0, beta_k=-const, linear=row)


def fit_arx(features: Array, target_k: Array, step_minutes: int) -> ArxModel:
    """Least squares of the one-step change under the sign constraints (module docstring).

    Parameters
    ----------
    features : shape (N, F), one-step ``levels-mass`` features of the training rows
    target_k : shape (N,), the measured change over the step, K
    """
    import clarabel

    schema = levels_mass(step_minutes)
    x = np.asarray(features, dtype=np.float64)
    y = np.asarray(target_k, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != schema.n_features or y.shape != (x.shape[0],):
        raise ValueError(
            f"expected features (N, {schema.n_features}) and target (N,), got {x.shape}, {y.shape}"
        )
    if x.shape[0] < 2 * len(TERMS):
        raise ValueError(f"armax needs at least {2 * len(TERMS)} training rows, got {x.shape[0]}")
    rows, const = design_rows(schema)
    g = x @ rows.T + const  # (N, n_terms)
    # columns scaled to unit RMS (theta = s * theta_scaled keeps every sign constraint)
    scale = np.sqrt(np.mean(g**2, axis=0))
    scale = np.where(scale > 0, scale, 1.0)
    gs = g / scale
    n = gs.shape[0]
    p_mat = gs.T @ gs / n
    q_vec = -(gs.T @ y) / n
    n_pull, n_in = len(PULL_TERMS), len(INPUT_TERMS)
    signed = n_pull + n_in
    # G theta + s = h, s >= 0: -theta_i <= 0 (signs), sum w <= 1, -(w_amb + w_nb) <= -MIN
    g_rows = np.zeros((signed + 2, len(TERMS)))
    g_rows[np.arange(signed), np.arange(signed)] = -1.0
    g_rows[signed, :n_pull] = 1.0 / scale[:n_pull]
    g_rows[signed + 1, :2] = -1.0 / scale[:2]
    h = np.zeros(signed + 2)
    h[signed] = 1.0
    h[signed + 1] = -MIN_RESTORING
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-10
    solver = clarabel.DefaultSolver(
        sp.triu(sp.csc_matrix(p_mat), format="csc"),
        q_vec,
        sp.csc_matrix(g_rows),
        h,
        [clarabel.NonnegativeConeT(h.size)],
        settings,
    )
    sol = solver.solve()
    if not str(sol.status).endswith("Solved"):
        raise ValueError(f"armax least squares did not solve: {sol.status}")
    theta = np.asarray(sol.x) / scale
    # clean the interior-point solution onto its constraints (moves of ~1e-10)
    theta[:signed] = np.maximum(theta[:signed], 0.0)
    pulls = theta[:n_pull]
    if pulls.sum() > 1.0:
        pulls *= 1.0 / pulls.sum()
    if pulls[0] + pulls[1] < MIN_RESTORING:
        pulls[0] += MIN_RESTORING - (pulls[0] + pulls[1])
    return ArxModel(step_minutes=int(step_minutes), coefficients=theta)


def fit_on_grid(grid: BaseGrid, step_minutes: int, train_mask: NDArray[np.bool_]
                ) -> tuple[ArxModel, int]:
    """The model fitted to every one-step window of ``grid`` lying inside ``train_mask``
    (base-grid booleans, shape (n,)), and the number of those windows. Numpy and Clarabel
    only (no torch). ValueError when there are too few."""
    samples = windows.rollout_samples(grid, step_minutes, levels_mass(step_minutes), 1)
    rows = windows.samples_inside(samples, np.asarray(train_mask, dtype=bool))
    x1, t1 = samples.first_step()
    return fit_arx(x1[rows], t1[rows], step_minutes), int(rows.size)


def from_terms(step_minutes: int, terms: Mapping[str, float]) -> ArxModel:
    """The model of named coefficients (an artifact's); ArtifactError naming a missing term."""
    missing = [t for t in TERMS if t not in terms]
    if missing:
        raise ArtifactError(f"armax coefficients: missing terms {missing}")
    extra = sorted(set(terms) - set(TERMS))
    if extra:
        raise ArtifactError(f"armax coefficients: unknown terms {extra}")
    return ArxModel(int(step_minutes), np.array([float(terms[t]) for t in TERMS]))
