"""Tests of models.icnn.training and models.icnn.crossval, and of the train and cv commands."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from models.icnn import artifact, crossval, fit_loop, masks, torch_factory, training
from models.icnn import features as ft
from models.icnn import torch_icnn as icnn
from models.icnn.features import BaseGrid
from service import cli

from rc_cases import DAY, START_S, disturbances, measurement_csv, rc_grid


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def lagged_grid(days: int = 40, seed: int = 1) -> BaseGrid:
    """A known linear system inside the "mpc" class (non-negative in the convex inputs):

    dT_{k+1} = 0.5 dT_k + 1e-4 solar_k + 1.5 q_k, where q_k (kWh, heating and cooling) is a
    random excitation plus a thermostat-like feedback that keeps the room near 23 C.
    """
    rng = np.random.default_rng(seed)
    n = days * DAY
    d = disturbances(rng, n)
    excitation = np.repeat(rng.uniform(-0.1, 0.1, n // 3 + 1), 3)[:n]
    room = np.full(n, 23.0)
    heat = np.zeros(n)
    for k in range(1, n - 1):
        heat[k] = np.clip(excitation[k] - 0.15 * (room[k] - 23.0), -0.3, 0.3)
        room[k + 1] = room[k] + 0.5 * (room[k] - room[k - 1]) + 1e-4 * d["solar"][k] + 1.5 * heat[k]
    return BaseGrid(START_S, room, d["neighbor"], d["ambient"], d["solar"], heat)


def persistence_1h(grid: BaseGrid, mask: np.ndarray) -> float:
    """1-hour MSE of predicting no change, on the rollout starts of ``mask``."""
    t = grid.room_temperature_c
    j = np.flatnonzero(mask)[9:-3]
    return float(np.mean((t[j + 3] - t[j]) ** 2))


# -- masks -------------------------------------------------------------------------------------
def test_window_inside_and_time_split() -> None:
    mask = np.array([1, 1, 1, 0, 1, 1, 1, 1], dtype=bool)
    starts = np.arange(8)
    inside = masks.window_inside(mask, starts, before=1, after=1)
    assert inside.tolist() == [False, True, False, False, False, True, True, False]
    train, val = training.time_split(8, 0.25)
    assert train.tolist() == [True] * 6 + [False] * 2 and val.tolist() == [False] * 6 + [True] * 2
    with pytest.raises(ValueError, match="validation_fraction"):
        training.time_split(8, 1.0)


def test_training_rows_never_read_the_validation_part() -> None:
    grid = rc_grid(days=6)
    samples = ft.training_samples(grid, 180)
    train, _ = training.time_split(len(grid), 0.5)
    rows = training.rows_inside(samples, train)
    last_read = samples.start_index[rows] + ft.periods_of(180)
    assert rows.size and last_read.max() < np.flatnonzero(~train)[0]


# -- fitting -----------------------------------------------------------------------------------
@pytest.mark.parametrize("arch", ["picnn", "ficnn"])
def test_amos_network_learns_a_linear_rc_room(arch: str) -> None:
    """Figures at the time of writing: 1-hour MSE 1.7e-3 K^2 (picnn-amos), 1.4e-3 K^2
    (ficnn-amos), against 0.42 K^2 for predicting no change; the noise floor is 7.5e-5 K^2.
    (An "mpc" network reaches only 1.4e-2 K^2 here: it must be non-decreasing in
    room_minus_ambient, and the room's loss to the ambient is decreasing in it.)"""
    grid = rc_grid()
    train, val = training.time_split(len(grid), 0.25)
    samples = ft.training_samples(grid, 20)
    result = training.fit(
        samples, arch, "amos", 20, rows=training.rows_inside(samples, train),
        validation=(grid, val), seed=0,
    )  # fmt: skip
    baseline = persistence_1h(grid, val)
    m = result.metrics
    assert m["1h_count"] and m["one_step_count"]
    assert m["1h"] < 0.01 * baseline and m["1h"] < 5e-3
    assert result.loss_history_k2[-1] < result.loss_history_k2[0]


def test_mpc_network_learns_a_linear_system_of_its_class() -> None:
    """Figure at the time of writing: picnn-mpc 1-hour MSE 2.0e-4 K^2 against 0.12 K^2 for
    predicting no change."""
    grid = lagged_grid()
    train, val = training.time_split(len(grid), 0.25)
    samples = ft.training_samples(grid, 20)
    result = training.fit(
        samples, "picnn", "mpc", 20, rows=training.rows_inside(samples, train),
        validation=(grid, val), seed=0,
    )  # fmt: skip
    assert result.icnn.constraint_violation() == 0.0
    assert result.metrics["1h"] < 0.01 * persistence_1h(grid, val)
    assert result.metrics["1h"] < 1e-3


def test_ensemble_members_learn_only_from_their_own_rows() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(0, 1, (400, ft.N_FEATURES))
    t = np.where(np.arange(400) < 200, 0.5, -0.5) + rng.normal(0, 0.01, 400)
    arch = icnn.Architecture.paper("picnn", "amos", 20, hidden=(4, 4), epochs=30)
    fit = training.train_ensemble(arch, x, t, [np.arange(200), np.arange(200, 400)])
    assert fit.n_train.tolist() == [200, 200] and fit.loss_history_k2.shape == (30, 2)
    assert np.mean(fit.icnns[0].predict(x)) == pytest.approx(0.5, abs=0.05)
    assert np.mean(fit.icnns[1].predict(x)) == pytest.approx(-0.5, abs=0.05)


def test_fit_checks_its_arguments_and_reports_progress() -> None:
    grid = rc_grid(days=4)
    samples = ft.training_samples(grid, 20)
    with pytest.raises(ValueError, match="samples are of 20 minutes"):
        training.fit(samples, "picnn", "mpc", 180)
    reports: list[fit_loop.EpochReport] = []
    result = training.fit(samples, "ficnn", "mpc", epochs=2, hidden=(3,), progress=reports.append)
    assert [r.epoch for r in reports] == [1, 2] and reports[0].epochs == 2
    assert result.architecture.hidden == (3,) and result.metrics["n_train"] == samples.target_k.size


def test_evaluate_defines_the_horizons_of_each_sampling_time() -> None:
    grid = rc_grid(days=5)
    rng = np.random.default_rng(0)
    for step, keys in ((20, {"one_step", "1h", "6h", "24h"}), (180, {"one_step", "6h", "24h"})):
        net = torch_factory.build(icnn.Architecture.paper("picnn", "amos", step), seed=1).to_numpy()
        metrics = training.evaluate(net, grid, rng.uniform(size=len(grid)) < 2)
        assert {k for k in metrics if not k.endswith("_count")} == keys
        assert all(metrics[f"{k}_count"] for k in keys)
    # a mask without any complete window gives no figure
    empty = training.evaluate(net, grid, np.arange(len(grid)) % 10 != 0)
    assert empty["6h"] is None and empty["6h_count"] == 0


# -- cross-validation --------------------------------------------------------------------------
def test_calendar_month_folds_and_equal_length_fallback() -> None:
    long = BaseGrid(
        START_S - 10 * 86400,  # 2024-12-22 .. about 13 months
        *(np.full(400 * DAY, 20.0) for _ in range(5)),
    )
    folds = crossval.make_folds(long)
    assert folds.kind == "calendar-months" and len(folds.labels) == 12
    # the 12 consecutive months with the most data: January .. December 2025
    assert folds.labels[0] == "2025-01" and folds.labels[-1] == "2025-12"
    assert np.all(folds.fold_of[: 10 * DAY] == -1)
    short = rc_grid(days=30)
    folds = crossval.make_folds(short)
    assert folds.kind == "equal-length" and len(folds.labels) == 12
    sizes = np.bincount(folds.fold_of[folds.fold_of >= 0])
    assert sizes.max() - sizes.min() <= 1


def test_cross_validate_shapes_its_result() -> None:
    grid = rc_grid(days=36)
    settings = crossval.CvSettings(repeats=2, epochs_scale=0.05, seed=3)
    seen: set[str] = set()
    result = crossval.cross_validate(grid, settings, lambda r: seen.add(r.label))
    doc = result.to_json()
    # the paper's four at two sampling times, the three leak forms at 20 minutes (armax: no
    # epochs to report)
    assert set(doc["networks"]) == set(crossval.NETWORKS) and len(seen) == 11
    for name, metrics in doc["networks"].items():
        paper = name in crossval.forms.PAPER_FORMS
        assert set(metrics) == ({"1h", "6h", "24h", "24h_180"} if paper else {"1h", "6h", "24h"})
        for v in metrics.values():
            assert set(v) == {"median", "iqr", "min", "max", "runs"} and len(v["runs"]) == 2
            assert v["min"] <= v["median"] <= v["max"] and v["iqr"] >= 0
    assert doc["folds"]["kind"] == "equal-length"
    assert all(len(s["validation"]) == 3 and len(s["training"]) == 9 for s in doc["splits"])
    assert doc["evaluation"]["1h"] == {"step_minutes": 20, "steps": 3, "max_starts": None}
    assert doc["evaluation_by_network"]["picnn-stable"]["24h"] == {"step_minutes": 20, "steps": 72}
    assert doc["training"]["epochs"] == {"20min": 1, "180min": 2}
    assert doc["training"]["rollout_steps"]["picnn-mass"] == {"20min": 6}
    assert all(c > 0 for v in doc["rollouts"].values() for cs in v.values() for c in cs)
    json.dumps(doc, allow_nan=False)


def test_train_command_writes_a_loadable_artifact(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = measurement_csv(rc_grid(days=8), tmp_path / "m.csv")
    out = tmp_path / "model.json"
    argv = ["train", "--data", str(data), "--arch", "picnn", "--variant", "mpc",
            "--step-minutes", "20", "--out", str(out),
            "--epochs", "2", "--hidden", "5,5"]  # fmt: skip
    assert cli.main(argv) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert "epoch 2/2" in captured.err
    assert summary["network"] == "picnn-mpc" and summary["hidden"] == [5, 5]
    loaded = artifact.load(out)
    assert loaded.icnn.arch == "picnn" and loaded.icnn.variant == "mpc"
    assert set(summary["metrics_k2"]) >= {"one_step", "1h", "6h", "train_one_step"}
    assert loaded.metadata.metrics["1h"] == summary["metrics_k2"]["1h"]
    assert loaded.metadata.training["samples"] == summary["samples"]


def test_train_command_reports_bad_data_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "bad.csv"
    path.write_text("timestamp,room_temp\n2025-01-01T00:20:00Z,22\n", encoding="utf-8")
    argv = ["train", "--data", str(path), "--arch", "ficnn", "--variant", "amos",
            "--step-minutes", "20", "--out", str(tmp_path / "m.json")]  # fmt: skip
    assert cli.main(argv) == 2
    assert "'room_temperature'" in capsys.readouterr().err


def _train(data: Path, out: Path, minutes: int = 20) -> list[str]:
    return ["train", "--data", str(data), "--arch", "picnn", "--variant", "mpc",
            "--step-minutes", str(minutes), "--out", str(out),
            "--epochs", "1", "--hidden", "4,4"]  # fmt: skip


def test_train_refuses_data_that_cannot_fill_the_features_and_a_validation_split(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    grid = rc_grid(days=3)
    four_hours = BaseGrid(grid.start_s, *(getattr(grid, f)[:13] for f in (
        "room_temperature_c", "neighbor_temperature_c", "ambient_temperature_c",
        "solar_irradiance_w_m2", "heat_energy_kwh")))  # fmt: skip
    data = measurement_csv(four_hours, tmp_path / "4h.csv")
    out = tmp_path / "m.json"
    assert cli.main(_train(data, out)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "training samples" in err and "need at least" in err
    assert not out.exists()
    # enough to train, but the last 15 % cannot hold a 6-hour rollout of the 180-min model
    data = measurement_csv(rc_grid(days=3), tmp_path / "3d.csv")
    assert cli.main([*_train(data, out, minutes=180), "--validation-fraction", "0.15"]) == 2
    err = capsys.readouterr().err.strip()
    assert "validation part" in err and "6 h rollouts" in err and not out.exists()


def test_train_warns_below_two_weeks_of_data(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = measurement_csv(rc_grid(days=3), tmp_path / "3d.csv")
    assert cli.main(_train(data, tmp_path / "m.json")) == 0
    captured = capsys.readouterr()
    assert "train: warning:" in captured.err and "fewer than the recommended 14" in captured.err
    assert json.loads(captured.out)["warnings"]
    enough = measurement_csv(rc_grid(days=15), tmp_path / "15d.csv")
    assert cli.main(_train(enough, tmp_path / "m2.json")) == 0
    captured = capsys.readouterr()
    assert "warning" not in captured.err and json.loads(captured.out)["warnings"] == []


def test_train_refuses_a_binary_file_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "data.csv"
    path.write_bytes(bytes(range(256)) * 64)
    assert cli.main(_train(path, tmp_path / "m.json")) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not a UTF-8 text file" in err


def test_cv_command_writes_json_and_plot(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = measurement_csv(rc_grid(days=24), tmp_path / "m.csv")
    argv = ["cv", "--data", str(data), "--repeats", "2", "--out", str(tmp_path / "cv"),
            "--epochs-scale", "0.05", "--workers", "1"]  # fmt: skip
    assert cli.main(argv) == 0
    err = capsys.readouterr().err
    assert "12 folds of equal length" in err
    doc = json.loads((tmp_path / "cv" / "cv.json").read_text())
    assert set(doc["networks"]["picnn-mpc"]) == {"1h", "6h", "24h", "24h_180"}
    assert set(doc["networks"]["armax"]) == {"1h", "6h", "24h"}
    png = (tmp_path / "cv" / "cv.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_cross_validate_in_two_processes_matches_one() -> None:
    grid = rc_grid(days=24)
    one = crossval.cross_validate(grid, crossval.CvSettings(repeats=2, epochs_scale=0.05))
    two = crossval.cross_validate(
        grid, crossval.CvSettings(repeats=2, epochs_scale=0.05, workers=2)
    )
    assert one.runs == two.runs
