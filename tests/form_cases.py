"""Random models of the leak forms and the linear baseline, and batched numeric rollouts of them.

The networks are random PICNNs over the levels schemas with leak coefficients of the order a
trained 20-minute model learns (a, b a few percent per step, a strong pull to the 3-hour mass);
the heat input matters (full cooling changes a step by a few tenths of a kelvin). Rollouts go
through ``stepping.run_steps``, the loop every rollout shares, with K = 1.
"""

from __future__ import annotations

import numpy as np

from models.icnn import features as ft
from models.icnn import stepping
from models.icnn.armax import PULL_TERMS, TERMS, ArxModel
from models.icnn.leak import Leak, leak_targets
from models.icnn.model import StepModel
from models.icnn.network import ICNN, random_icnn
from models.icnn.rollout import Horizon, RolloutWindow
from models.icnn.schema import LEVELS, FeatureSchema, levels_mass

FORMS = ("leak", "stable", "mass", "armax")


def scaling(schema: FeatureSchema, periods: int) -> tuple[np.ndarray, np.ndarray]:
    mean, std = np.zeros(schema.n_features), np.ones(schema.n_features)
    for i, name in enumerate(schema.names):
        if name.startswith("solar"):
            mean[i], std[i] = 200.0, 250.0
        elif name.startswith("time"):
            std[i] = 0.7
        elif name == "ambient_c":
            mean[i], std[i] = 20.0, 5.0
        elif name.endswith("_minus_ambient"):
            mean[i], std[i] = 3.0, 4.0
        elif name == "room_minus_neighbor0":
            std[i] = 1.0
        elif name == "heat_energy":
            mean[i], std[i] = -0.1 * periods, 0.2 * periods
    return mean, std


def leak_of(variant: str, schema: FeatureSchema, rng: np.random.Generator) -> Leak:
    n = len(leak_targets(schema))
    c = np.array([rng.uniform(0.02, 0.08), rng.uniform(0.02, 0.08)])
    if n > 2:
        c = np.concatenate([c, [rng.uniform(0.1, 0.4)], rng.uniform(0.0, 0.05, n - 3)])
    return Leak(c, slope_cap=None if variant == "leak" else 0.5)


def random_form(variant: str, rng: np.random.Generator, step_minutes: int = 20) -> StepModel:
    """A random model of a leak form ("leak", "stable", "mass") or the baseline ("armax").

    A network whose output unit is dead at typical inputs (the heat would not act) is drawn
    again.
    """
    if variant == "armax":
        return random_arx(rng, step_minutes)
    for _ in range(50):
        model = _random_network(variant, rng, step_minutes)
        mean, std = scaling(model.schema, ft.periods_of(step_minutes))
        x = mean + std * rng.normal(0, 1, (200, model.schema.n_features))
        shifted = x.copy()
        shifted[:, model.schema.index("heat_energy")] += 0.1
        if np.mean(model.predict(shifted) != model.predict(x)) > 0.95:
            return model
    raise AssertionError("no random network with a live output")


def _random_network(variant: str, rng: np.random.Generator, step_minutes: int) -> ICNN:
    periods = ft.periods_of(step_minutes)
    schema = levels_mass(step_minutes) if variant == "mass" else LEVELS
    mean, std = scaling(schema, periods)
    return random_icnn(
        "picnn",
        variant,  # type: ignore[arg-type]
        rng,
        step_minutes=step_minutes,
        hidden=(6, 6),
        convex_index=schema.convex_index,
        context_index=schema.context_index,
        input_mean=mean,
        input_std=std,
        output_scale_k=0.1 * np.sqrt(periods),
        beta_k=0.8 * np.sqrt(periods),
        schema=schema,
        leak=leak_of(variant, schema, rng),
    )


def random_arx(rng: np.random.Generator, step_minutes: int = 20) -> ArxModel:
    pulls = rng.dirichlet(np.ones(len(PULL_TERMS) + 1))[:-1] * 0.9
    rest = np.concatenate(
        [[rng.uniform(1.0, 3.0)], rng.uniform(0.0, 1e-3, 3), rng.normal(0, 0.05, 2), [0.05]]
    )
    assert len(pulls) + len(rest) == len(TERMS)
    return ArxModel(step_minutes, np.concatenate([pulls, rest]))


def random_window(hz: Horizon, rng: np.random.Generator, batch: int = 1) -> RolloutWindow:
    h, f = hz.history_periods, hz.forecast_periods
    t0 = 1467374400 + 1200 * rng.integers(0, 72, batch)
    room = 23.5 + rng.normal(0.0, 0.5, (batch, 1)) + rng.normal(0, 0.05, (batch, h + 1))
    ambient = 22.0 + rng.normal(0.0, 3.0, (batch, 1)) + np.sin(np.arange(h + f + 1) / 18.0)
    solar = rng.normal(350.0, 200.0, (batch, 1)) + 100 * np.sin(np.arange(h + f) / 10)
    solar = np.clip(solar, 0, None)
    return RolloutWindow(
        start_s=t0.astype(np.int64),
        room_history_c=room,
        neighbor_c=room[:, -1] + rng.normal(0.0, 0.5, batch),
        ambient_c=ambient,
        solar_w_m2=solar,
    )


def simulate(hz: Horizon, window: RolloutWindow, heat_kwh: np.ndarray) -> np.ndarray:
    """Numeric rollout (B, S), C, of ``hz`` from ``window`` with heat (B, S) kWh per step."""
    specs = hz.specs
    known = stepping.known_columns(
        specs, window.start_s, window.ambient_c, window.solar_w_m2, window.neighbor_c
    )

    def advance(s: int, x: np.ndarray) -> np.ndarray:
        out: np.ndarray = hz.steps[s].model.predict(x[..., 0])[..., None]
        return out

    ends = stepping.run_steps(
        specs, known, window.room_history_c[..., None], heat_kwh[..., None], advance
    )
    return np.stack([e[..., 0] for e in ends], axis=1)
