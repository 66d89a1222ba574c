"""Tests of models.icnn.features (the paper's eq. 9 features) and models.icnn.rollout."""

from __future__ import annotations

import math

import numpy as np
import pytest

from models.icnn import features as ft
from models.icnn import rollout
from models.icnn.features import BaseGrid
from models.icnn.network import ICNN, random_icnn

MIDNIGHT_S = 1748736000  # 2025-06-01T00:00:00Z


def hand_grid(n: int = 16) -> BaseGrid:
    """T_j = 20 + 0.1 j^2, neighbour 21, ambient 10 + j, solar 100 j, heat -0.01 j."""
    j = np.arange(n, dtype=np.float64)
    return BaseGrid(
        start_s=MIDNIGHT_S,
        room_temperature_c=20.0 + 0.1 * j**2,
        neighbor_temperature_c=np.full(n, 21.0),
        ambient_temperature_c=10.0 + j,
        solar_irradiance_w_m2=100.0 * j,
        heat_energy_kwh=-0.01 * j,
    )


def random_grid(rng: np.random.Generator, n: int = 300) -> BaseGrid:
    return BaseGrid(
        start_s=MIDNIGHT_S,
        room_temperature_c=22.0 + np.cumsum(rng.normal(0, 0.1, n)),
        neighbor_temperature_c=22.0 + rng.normal(0, 0.5, n),
        ambient_temperature_c=15.0 + 5 * np.sin(np.arange(n) / 20),
        solar_irradiance_w_m2=np.abs(rng.normal(200, 150, n)),
        heat_energy_kwh=-np.abs(rng.normal(0.1, 0.1, n)),
    )


def model(arch: str, step_minutes: int, rng: np.random.Generator, variant: str = "mpc") -> ICNN:
    convex = tuple(range(ft.N_FEATURES)) if arch == "ficnn" else ft.CONVEX_INDEX
    context = () if arch == "ficnn" else ft.CONTEXT_INDEX
    return random_icnn(
        arch,  # type: ignore[arg-type]
        variant,  # type: ignore[arg-type]
        rng,
        step_minutes=step_minutes,
        hidden=(5, 5),
        convex_index=convex,
        context_index=context,
        input_mean=np.array([200, 200, 200, 0, 0, 0, 7, 0, 0, 0, -0.1]),
        input_std=np.array([150, 150, 150, 0.7, 0.7, 0.5, 3, 0.1, 0.1, 0.1, 0.1]),
    )


def test_training_samples_20_minutes_by_hand() -> None:
    s = ft.training_samples(hand_grid(), 20)
    assert s.step_minutes == 20 and s.n_dropped == 0
    # first sample at j = 3 (delta_k2 reaches back three periods), last at n - 2
    assert s.start_index.tolist() == list(range(3, 15))
    h = 2 * math.pi / 24  # 01:00 UTC
    expected = [300, 200, 100, math.sin(h), math.cos(h), -0.1, 7.9, 0.5, 0.3, 0.1, -0.03]
    np.testing.assert_allclose(s.features[0], expected, rtol=0, atol=1e-12)
    assert s.target_k[0] == pytest.approx(0.7, abs=1e-12)


def test_training_samples_60_minutes_by_hand() -> None:
    s = ft.training_samples(hand_grid(), 60)
    assert s.start_index.tolist() == [9, 10, 11, 12]
    h = 2 * math.pi * 3 / 24  # 03:00 UTC
    expected = [1000, 700, 400, math.sin(h), math.cos(h), 7.1, 9.1, 4.5, 2.7, 0.9, -0.30]
    np.testing.assert_allclose(s.features[0], expected, rtol=0, atol=1e-12)
    assert s.target_k[0] == pytest.approx(6.3, abs=1e-12)


def test_training_samples_drop_missing_values() -> None:
    g = hand_grid()
    heat = g.heat_energy_kwh.copy()
    heat[5] = np.nan  # used only by the sample starting at j = 5
    room = g.room_temperature_c.copy()
    room[14] = np.nan  # target of j = 13, start of j = 14, history of nothing later
    grid = BaseGrid(
        g.start_s,
        room,
        g.neighbor_temperature_c,
        g.ambient_temperature_c,
        g.solar_irradiance_w_m2,
        heat,
    )
    s = ft.training_samples(grid, 20)
    assert s.n_candidates == 12 and s.n_dropped == 3
    assert 5 not in s.start_index and 13 not in s.start_index and 14 not in s.start_index
    assert np.all(np.isfinite(s.features)) and np.all(np.isfinite(s.target_k))


def test_periods_of_rejects_steps_off_the_base_grid() -> None:
    assert ft.periods_of(180) == 9
    with pytest.raises(ValueError, match="multiple of 20"):
        ft.periods_of(30)


@pytest.mark.parametrize(("arch", "step"), [("picnn", 20), ("ficnn", 20), ("picnn", 180)])
def test_rollout_of_one_step_equals_predict_on_training_samples(arch: str, step: int) -> None:
    rng = np.random.default_rng(1)
    grid = random_grid(rng)
    net = model(arch, step, rng)
    samples = ft.training_samples(grid, step)
    horizon = rollout.Horizon.from_segments([(net, 1)])
    window = rollout.RolloutWindow.from_grid(grid, horizon, samples.start_index)
    heat, measured = rollout.measured_step_values(grid, horizon, samples.start_index)
    result = rollout.rollout(horizon, window, heat)
    np.testing.assert_allclose(result.delta_k[:, 0], net.predict(samples.features), atol=1e-12)
    np.testing.assert_allclose(measured[:, 0] - window.room_history_c[:, -1], samples.target_k)


def test_feature_expressions_are_non_negative_in_the_unknowns() -> None:
    rng = np.random.default_rng(2)
    grid = random_grid(rng)
    m20, m180 = model("picnn", 20, rng), model("picnn", 180, rng)
    horizon = rollout.Horizon.from_segments([(m20, 3), (m180, 2)])
    starts = rollout.valid_starts(grid, horizon)[:40]
    window = rollout.RolloutWindow.from_grid(grid, horizon, starts)
    expr = rollout.feature_expressions(horizon, window)
    n_steps = horizon.n_steps
    assert expr.shape == (starts.size, n_steps, ft.N_FEATURES, 1 + 2 * n_steps)
    convex = expr[:, :, list(ft.CONVEX_INDEX), 1:]
    assert np.all(convex >= 0.0)
    # context features do not depend on the unknowns (room_minus_neighbor held constant)
    assert np.all(expr[:, :, list(ft.CONTEXT_INDEX), 1:] == 0.0)
    for s in range(n_steps):
        # step s depends on the predictions of earlier steps only, and on its own heat only
        assert np.all(expr[:, s, :, 1 + s : 1 + n_steps] == 0.0)
        heat = expr[:, s, ft.HEAT_ENERGY_INDEX, 1 + n_steps :]
        np.testing.assert_array_equal(heat, np.eye(n_steps)[s][None, :].repeat(starts.size, 0))
    # the 180-minute step at period 3 sees all three 20-minute predictions in delta_k
    np.testing.assert_array_equal(expr[:, 3, ft.FEATURE_NAMES.index("delta_k"), 1:4], 1.0)


def test_first_step_expression_equals_the_training_features() -> None:
    rng = np.random.default_rng(3)
    grid = random_grid(rng)
    net = model("picnn", 20, rng)
    samples = ft.training_samples(grid, 20)
    horizon = rollout.Horizon.from_segments([(net, 3)])
    starts = np.intersect1d(rollout.valid_starts(grid, horizon), samples.start_index)
    window = rollout.RolloutWindow.from_grid(grid, horizon, starts)
    expr = rollout.feature_expressions(horizon, window)
    rows = np.searchsorted(samples.start_index, starts)
    heat = samples.features[rows, ft.HEAT_ENERGY_INDEX]
    x0 = expr[:, 0, :, 0] + expr[:, 0, :, 1 + horizon.n_steps] * heat[:, None]
    np.testing.assert_allclose(x0, samples.features[rows], atol=1e-12)


def test_multi_step_mse_matches_a_manual_rollout() -> None:
    rng = np.random.default_rng(4)
    grid = random_grid(rng)
    net = model("ficnn", 20, rng, variant="amos")
    horizon = rollout.Horizon.from_segments([(net, 3)])
    starts = rollout.valid_starts(grid, horizon)
    mse, count = rollout.multi_step_mse(grid, horizon)
    assert count == starts.size
    # the same rollout by hand: feed each prediction back into the next step's features
    room = grid.room_temperature_c
    temp = {p: room[starts + p] for p in range(-3, 1)}
    for j in range(3):
        x = ft.feature_expressions(
            time_s=grid.time_s[starts + j].astype(np.float64),
            temperature=np.stack([temp[j - i] for i in range(4)], axis=-1)[..., None],
            ambient_c=grid.ambient_temperature_c[starts + j],
            solar_w_m2=np.stack(
                [grid.solar_irradiance_w_m2[starts + j - i] for i in range(3)], axis=-1
            ),
            room_minus_neighbor=(temp[0] - grid.neighbor_temperature_c[starts])[:, None],
            heat_energy=grid.heat_energy_kwh[starts + j][:, None],
        )[..., 0]
        temp[j + 1] = temp[j] + net.predict(x)
    manual = float(np.mean((temp[3] - room[starts + 3]) ** 2))
    assert mse == pytest.approx(manual, rel=1e-12)


def test_valid_starts_skip_windows_with_missing_values() -> None:
    rng = np.random.default_rng(5)
    g = random_grid(rng, 100)
    room = g.room_temperature_c.copy()
    room[50] = np.nan
    grid = BaseGrid(
        g.start_s,
        room,
        g.neighbor_temperature_c,
        g.ambient_temperature_c,
        g.solar_irradiance_w_m2,
        g.heat_energy_kwh,
    )
    net = model("picnn", 20, rng)
    horizon = rollout.Horizon.from_segments([(net, 3)])
    starts = rollout.valid_starts(grid, horizon)
    h, f = horizon.history_periods, horizon.forecast_periods
    assert starts.size > 0
    assert not np.any((starts - h <= 50) & (starts + f >= 50))


def test_horizon_needs_short_steps_before_long_ones() -> None:
    rng = np.random.default_rng(6)
    m20, m180 = model("picnn", 20, rng), model("picnn", 180, rng)
    with pytest.raises(ValueError, match="which no step predicts"):
        rollout.Horizon.from_segments([(m180, 1), (m20, 3)])
    h = rollout.Horizon.from_segments([(m20, 3), (m180, 2)])
    assert h.forecast_periods == 3 + 18 and h.history_periods == 27 - 3


def test_rollout_equals_the_affine_expressions_evaluated() -> None:
    """The numeric rollout and the MPC's affine feature expressions are one model."""
    rng = np.random.default_rng(6)
    grid = random_grid(rng, 600)
    m20, m180 = model("picnn", 20, rng), model("picnn", 180, rng)
    horizon = rollout.Horizon.from_segments([(m20, 6), (m180, 3)])
    starts = rollout.valid_starts(grid, horizon)[:25]
    window = rollout.RolloutWindow.from_grid(grid, horizon, starts)
    heat = -np.abs(rng.normal(0.2, 0.2, (starts.size, horizon.n_steps)))
    result = rollout.rollout(horizon, window, heat)
    expr = rollout.feature_expressions(horizon, window)
    n = horizon.n_steps
    delta = np.zeros((starts.size, n))
    for s, step in enumerate(horizon.steps):
        e = expr[:, s]
        x = e[..., 0] + np.einsum("bfr,br->bf", e[..., 1 : 1 + n], delta)
        x += np.einsum("bfr,br->bf", e[..., 1 + n :], heat)
        delta[:, s] = step.model.predict(x)
    np.testing.assert_allclose(result.delta_k, delta, rtol=1e-12, atol=1e-12)


@pytest.mark.slow  # 1000 rollouts of a week
def test_long_rollouts_need_memory_linear_in_the_steps() -> None:
    """1000 rollouts of 504 steps (a week of 20 minutes): once 41.7 GiB, now a few MB."""
    import tracemalloc

    rng = np.random.default_rng(7)
    steps, batch = 504, 1000
    grid = random_grid(rng, steps + 10)
    horizon = rollout.Horizon.from_segments([(model("picnn", 20, rng), steps)])
    starts = np.full(batch, horizon.history_periods)
    window = rollout.RolloutWindow.from_grid(grid, horizon, starts)
    heat = np.zeros((batch, steps))
    tracemalloc.start()
    try:
        result = rollout.rollout(horizon, window, heat)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert result.room_temperature_c.shape == (batch, steps)
    assert np.all(np.isfinite(result.room_temperature_c))
    assert peak < 64 * 2**20, f"peak {peak / 2**20:.0f} MiB"
    with pytest.raises(ValueError, match="use rollout"):
        rollout.feature_expressions(horizon, window)
