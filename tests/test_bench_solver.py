"""``icnn-mpc bench-solver`` end to end: simulated data, model artifacts, bench.json and plot."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from models.icnn.artifact import save
from service.cli import main

from mpc_cases import random_network, simulated_table


@pytest.mark.slow  # simulates days, solves with every solver, draws the figure
def test_bench_solver_writes_the_documented_figures(tmp_path: Path) -> None:
    data = tmp_path / "data.csv"
    simulated_table(data, "2021-07-01", 3, seed=4)
    rng = np.random.default_rng(0)
    paths = []
    for minutes in (20, 180):
        path = tmp_path / f"m{minutes}.json"
        save(path, random_network("picnn", "mpc", minutes, rng))
        paths += ["--model", str(path)]
    out = tmp_path / "bench" / "bench.json"
    status = main(
        [
            "bench-solver",
            *paths,
            "--data",
            str(data),
            "--cases",
            "3",
            "--solvers",
            "clarabel,cobyla",
            "--out",
            str(out),
            "--seed",
            "1",
        ]
    )
    assert status == 0
    doc = json.loads(out.read_text())
    assert out.with_suffix(".png").stat().st_size > 1000
    assert doc["cases"] == 3 and len(doc["per_case"]) == 3
    exact, baseline = doc["solvers"]["clarabel"], doc["solvers"]["cobyla"]
    for figures in (exact, baseline):
        for key in (
            "median_ms",
            "p95_ms",
            "speedup_vs_cobyla",
            "max_objective_gap_rel",
            "max_violation_k",
        ):
            assert key in figures
    assert baseline["speedup_vs_cobyla"] == 1.0
    assert exact["max_gap_vs_cobyla_rel"] <= 1e-6
    assert exact["max_gap_vs_cobyla_abs"] <= 1e-6 * abs(exact["max_objective_gap_abs"]) + 1e-9
    assert exact["max_violation_k"] <= 1e-7
    for case in doc["per_case"]:
        # every case recorded: state, and each solver's cost, status, message and time
        assert isinstance(case["start_index"], int)
        assert case["case_type"] in ("trivial", "upper only", "lower bound")
        mine, theirs = case["solvers"]["clarabel"], case["solvers"]["cobyla"]
        for record in (mine, theirs):
            assert {"cost", "status", "message", "time_ms", "gap_abs", "gap_rel"} <= set(record)
        assert mine["cost"] <= theirs["cost"] * (1 + 1e-6) + 1e-9
        assert mine["status"] == "optimal"
        assert mine["certificate"]["gap"] <= 1e-6 * mine["cost"] + 1e-9


def test_bench_solver_refuses_unknown_solvers_and_missing_models(tmp_path: Path, capsys) -> None:
    rng = np.random.default_rng(0)
    model = tmp_path / "m20.json"
    save(model, random_network("picnn", "mpc", 20, rng))
    data = tmp_path / "missing.csv"
    assert (
        main(["bench-solver", "--model", str(model), "--data", str(data), "--solvers", "gurobi"])
        == 2
    )
    assert "gurobi" in capsys.readouterr().err
    assert (
        main(["bench-solver", "--model", str(model), "--data", str(data), "--steps", "180:2"]) == 2
    )
    assert "180" in capsys.readouterr().err


@pytest.mark.slow  # simulates days and runs COBYLA
def test_bench_solver_refuses_non_mpc_models_for_the_exact_solvers(tmp_path: Path, capsys) -> None:
    data = tmp_path / "data.csv"
    simulated_table(data, "2021-07-01", 2, seed=5)
    rng = np.random.default_rng(1)
    model = tmp_path / "m20.json"
    save(model, random_network("picnn", "amos", 20, rng))
    argv = ["bench-solver", "--model", str(model), "--data", str(data), "--steps", "20:3"]
    out = tmp_path / "bench.json"
    assert main([*argv, "--solvers", "clarabel,cobyla", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "picnn-amos" in err and "'mpc'" in err and "cobyla" in err
    assert len(err.strip().splitlines()) == 1 and not out.exists()
    # the baseline alone still runs on such models
    assert main([*argv, "--solvers", "cobyla", "--cases", "2", "--out", str(out)]) == 0
