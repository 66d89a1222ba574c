"""Gap filling (models.gaps): interior gaps interpolated, the edge rules, the limits."""

from __future__ import annotations

import numpy as np
import pytest

from models.gaps import fill_short_gaps, missing_runs

NAN = np.nan


def _random_series(rng: np.random.Generator, n: int) -> np.ndarray:
    """Values with NaN runs of random length inside and, often, at both ends."""
    values = rng.normal(20.0, 5.0, n)
    i = 0
    while i < n:
        i += int(rng.integers(1, 8))
        length = int(rng.integers(1, 7))
        values[i : i + length] = NAN
        i += length
    if rng.random() < 0.6:
        values[: int(rng.integers(1, 6))] = NAN
    if rng.random() < 0.6:
        values[n - int(rng.integers(1, 6)) :] = NAN
    return values


def test_missing_runs_are_start_stop_pairs_in_order() -> None:
    assert missing_runs([NAN, 1.0, NAN, NAN, 2.0, np.inf]) == [(0, 1), (2, 4), (5, 6)]
    assert missing_runs([1.0, 2.0]) == []
    assert missing_runs([]) == []


def test_an_interior_gap_is_interpolated_and_counted() -> None:
    out, count = fill_short_gaps([1.0, NAN, NAN, 4.0], 2, edges="leave")
    assert out.tolist() == [1.0, 2.0, 3.0, 4.0] and count == 2


def test_a_gap_longer_than_max_run_stays_missing() -> None:
    out, count = fill_short_gaps([1.0, NAN, NAN, NAN, 5.0, NAN, 7.0], 2, edges="hold")
    assert np.isnan(out[1:4]).all() and out[5] == 6.0 and count == 1
    out, count = fill_short_gaps([1.0, NAN, 3.0], 0, edges="hold")
    assert np.isnan(out[1]) and count == 0


def test_the_leave_rule_keeps_the_ends_missing() -> None:
    out, count = fill_short_gaps([NAN, 2.0, NAN, 4.0, NAN], 3, edges="leave")
    assert np.isnan(out[0]) and np.isnan(out[4]) and out[2] == 3.0 and count == 1


def test_the_hold_rule_takes_the_nearest_known_value_at_the_ends() -> None:
    out, count = fill_short_gaps([NAN, NAN, 2.0, NAN, 4.0, NAN], 2, edges="hold")
    assert out.tolist() == [2.0, 2.0, 2.0, 3.0, 4.0, 4.0] and count == 4
    out, count = fill_short_gaps([NAN, NAN, NAN, 2.0], 2, edges="hold")  # too long to hold
    assert np.isnan(out[:3]).all() and count == 0


def test_a_series_without_a_known_value_stays_missing() -> None:
    for edges in ("leave", "hold"):
        out, count = fill_short_gaps([NAN, NAN], 5, edges=edges)  # type: ignore[arg-type]
        assert np.isnan(out).all() and count == 0


def test_interpolation_is_linear_in_the_positions() -> None:
    out, _ = fill_short_gaps([0.0, NAN, 10.0], 1, edges="leave", positions=[0, 9, 10])
    assert out[1] == 9.0


def test_the_input_is_not_changed_and_known_values_stay() -> None:
    values = np.array([1.0, NAN, 3.0])
    out, _ = fill_short_gaps(values, 1, edges="leave")
    assert np.isnan(values[1]) and out is not values and out[[0, 2]].tolist() == [1.0, 3.0]


@pytest.mark.parametrize("seed", range(50))
def test_every_filled_value_is_numpy_interp_over_the_known_values(seed: int) -> None:
    """Bit for bit: the filler agrees with one np.interp over all known values (which holds its
    end values), restricted to the gaps it may fill."""
    rng = np.random.default_rng(seed)
    values = _random_series(rng, int(rng.integers(2, 80)))
    if np.isnan(values).all():
        values[-1] = 3.0
    positions = 1_465_000_000 + 60 * np.cumsum(rng.integers(1, 4, values.size))
    known = np.isfinite(values)
    reference = np.interp(positions, positions[known], values[known])
    for max_run in range(7):
        for edges in ("leave", "hold"):
            out, count = fill_short_gaps(values, max_run, edges=edges,  # type: ignore[arg-type]
                                         positions=positions)
            may_fill = np.zeros(values.size, dtype=bool)
            for start, stop in missing_runs(values):
                interior = start > 0 and stop < values.size
                may_fill[start:stop] = stop - start <= max_run and (interior or edges == "hold")
            expected = np.where(may_fill, reference, values)
            assert np.array_equal(out, expected, equal_nan=True)
            assert count == int(may_fill.sum())


def test_wrong_input_is_refused() -> None:
    with pytest.raises(ValueError, match="one-dimensional"):
        fill_short_gaps(np.zeros((2, 2)), 1, edges="leave")
    with pytest.raises(ValueError, match="max_run"):
        fill_short_gaps([1.0], -1, edges="leave")
    with pytest.raises(ValueError, match="edges"):
        fill_short_gaps([1.0], 1, edges="both")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="positions"):
        fill_short_gaps([1.0, 2.0], 1, edges="leave", positions=[0])
