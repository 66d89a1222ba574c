"""Rollout samples, K-step training through the shared loop, and the physics-informed ARX."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from models.icnn import armax, forms, multistep, training
from models.icnn import features as ft
from models.icnn import torch_icnn as icnn
from models.icnn.schema import LEVELS, PAPER, levels_mass

from rc_cases import measurement_csv, rc_grid


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def test_rollout_samples_hold_the_measured_windows() -> None:
    grid = rc_grid(days=6)
    samples = multistep.rollout_samples(grid, 20, PAPER, 4)
    assert samples.known.shape == (samples.size, 4, 7)
    j = samples.start_index
    np.testing.assert_array_equal(samples.target_c[:, 2], grid.room_temperature_c[j + 3])
    np.testing.assert_array_equal(samples.history_c[:, -1], grid.room_temperature_c[j])
    np.testing.assert_allclose(samples.heat_kwh[:, 1], grid.heat_energy_kwh[j + 1])
    # the first step's features are eq. 9's one-step samples
    one = ft.training_samples(grid, 20)
    x, t = samples.first_step()
    rows = np.searchsorted(one.start_index, j)
    np.testing.assert_allclose(x, one.features[rows], atol=1e-12)
    np.testing.assert_allclose(t, one.target_k[rows], atol=1e-12)
    # windows inside a mask read nothing outside it
    mask = np.arange(len(grid)) < len(grid) // 2
    inside = multistep.samples_inside(samples, mask)
    assert np.all(j[inside] + 4 < len(grid) // 2) and np.all(j[inside] >= 3)


def test_armax_recovers_a_linear_rc_room() -> None:
    """rc_grid: T+ = T + 0.03 (T_amb - T) + 0.05 (T_nb - T) + 5e-4 solar + 2 q + noise."""
    grid = rc_grid(days=40, noise_k=0.002)
    samples = multistep.rollout_samples(grid, 20, levels_mass(20), 1)
    x, t = samples.first_step()
    model = armax.fit_arx(x, t, 20)
    terms = model.terms()
    assert terms["ambient"] == pytest.approx(0.03, rel=0.05)
    assert terms["neighbor"] == pytest.approx(0.05, rel=0.05)
    assert terms["heat_energy"] == pytest.approx(2.0, rel=0.03)
    assert terms["solar_k"] == pytest.approx(5e-4, rel=0.05)
    for lag in ("lag1", "lag2", "lag3", "mass_3h", "mass_12h"):
        assert terms[lag] < 5e-3
    assert model.stable_by_construction and min(terms.values()) >= -1.0


def test_armax_keeps_its_signs_where_the_data_would_break_them() -> None:
    """Heat that appears to cool (a sign error in the data) gives theta_q = 0, not < 0."""
    grid = rc_grid(days=20)
    samples = multistep.rollout_samples(grid, 20, levels_mass(20), 1)
    x, t = samples.first_step()
    x[:, levels_mass(20).index("heat_energy")] *= -1.0
    terms = armax.fit_arx(x, t, 20).terms()
    assert terms["heat_energy"] == pytest.approx(0.0, abs=1e-9)
    assert sum(terms[p] for p in armax.PULL_TERMS) <= 1.0 + 1e-12
    with pytest.raises(ValueError, match="at least"):
        armax.fit_arx(x[:5], t[:5], 20)


def test_training_loss_is_the_validation_rollout() -> None:
    """Training (torch) and validation (numpy) roll out through the same loop and features."""
    grid = rc_grid(days=6)
    a = icnn.Architecture.paper("picnn", "stable", 20, hidden=(4, 4), epochs=1)
    samples = multistep.rollout_samples(grid, 20, LEVELS, 6)
    rows = np.arange(samples.size)
    x1, t1 = samples.first_step()
    scaling = training.scaling_of(x1, t1)
    fit = multistep.train_rollout_ensemble(
        a, samples, [rows], lr=1e-2, batch_size=256, seed=0, scalings=[scaling]
    )
    inv = 1.0 / fit.module.output_scale_k
    with torch.no_grad():
        loss = multistep.rollout_loss(
            fit.module,
            samples.specs,
            torch.from_numpy(samples.known)[None],
            torch.from_numpy(samples.history_c)[None],
            torch.from_numpy(samples.heat_kwh)[None],
            torch.from_numpy(samples.target_c)[None],
            inv,
        )
    net = fit.module.to_numpy(0)
    predicted = multistep.simulate(samples, net.predict)
    mse = np.mean((predicted - samples.target_c) ** 2) * float(inv[0]) ** 2
    assert float(loss[0]) == pytest.approx(mse, rel=1e-10)


def test_members_learn_only_from_their_own_rows() -> None:
    grid = rc_grid(days=12)
    third = np.arange(len(grid)) * 3 // len(grid)
    a, b, c = (third == k for k in range(3))
    settings = forms.FitSettings(epochs=1, hidden=(3,), seed=1)
    with_b = forms.fit_members("picnn-stable", grid, 20, [a, b], settings)
    with_c = forms.fit_members("picnn-stable", grid, 20, [a, c], settings)
    assert with_b.n_train == with_c.n_train
    x = np.random.default_rng(0).normal(0, 1, (20, LEVELS.n_features)) + 3
    np.testing.assert_array_equal(with_b.models[0].predict(x), with_c.models[0].predict(x))
    assert not np.allclose(with_b.models[1].predict(x), with_c.models[1].predict(x))
    assert with_b.rollout_steps == 6
    with pytest.raises(ValueError, match="no complete training window"):
        forms.fit_members("armax", grid, 20, [np.zeros(len(grid), dtype=bool)])


@pytest.mark.parametrize("name", ["picnn-stable", "picnn-mass", "armax"])
def test_the_stable_forms_learn_the_rc_room_over_six_hours(name: str) -> None:
    grid = rc_grid(days=30)
    train, val = training.time_split(len(grid), 0.25)
    result = forms.train_model(
        name, grid, 20, train, forms.FitSettings(epochs=4, seed=2), validation_mask=val
    )
    persistence = float(np.var(np.diff(grid.room_temperature_c[::18])))
    six_hours = result.metrics["6h"]
    assert isinstance(six_hours, float) and six_hours < 0.05 * persistence, (
        six_hours,
        persistence,
    )
    assert result.model.stable_by_construction


def test_the_paper_forms_train_on_rollouts_too() -> None:
    grid = rc_grid(days=8)
    train, val = training.time_split(len(grid), 0.25)
    settings = forms.FitSettings(epochs=1, rollout_steps=3, hidden=(4,))
    result = forms.train_model("picnn-mpc", grid, 20, train, settings, validation_mask=val)
    assert result.rollout_steps == 3 and result.model.schema.name == "paper"
    assert result.metrics["1h"] is not None and not result.model.stable_by_construction


@pytest.mark.parametrize(
    ("arch", "variant"), [("armax", None), ("picnn", "mass"), ("picnn", "stable")]
)
def test_train_command_takes_the_new_forms(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], arch: str, variant: str | None
) -> None:
    from models.icnn import artifact
    from service import cli

    data = measurement_csv(rc_grid(days=8), tmp_path / "m.csv")
    out = tmp_path / "model.json"
    argv = ["train", "--data", str(data), "--arch", arch, "--step-minutes", "20"]
    argv += ["--out", str(out), "--epochs", "1", "--hidden", "3", "--rollout-steps", "2"]
    if variant:
        argv += ["--variant", variant]
    assert cli.main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    loaded = artifact.load(out).icnn
    assert loaded.name == summary["network"] and loaded.stable_by_construction
    assert {"1h", "6h", "24h", "train_one_step"} <= set(summary["metrics_k2"])
    # a variant that belongs to another arch is one line and status 2
    bad = ["train", "--data", str(data), "--arch", "ficnn", "--variant", "mass"]
    assert cli.main([*bad, "--step-minutes", "20", "--out", str(out)]) == 2
    assert "ficnn" in capsys.readouterr().err
