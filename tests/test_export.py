"""``icnn-mpc export``: the store's readings become a measurement table that train reads back."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from models.icnn.dataset import read_measurement_table
from service.cli import main
from service.store import GridRow, Store

T0 = 1_625_097_600  # 2021-07-01T00:00:00Z


def test_export_writes_the_table_train_reads(tmp_path: Path) -> None:
    store = Store(tmp_path / "store.sqlite")
    rng = np.random.default_rng(0)
    rows = []
    for k in range(1, 73):
        row = GridRow(T0 + 1200 * k, 24 + rng.normal(), 23.0, 20.0 + k / 10, 300.0, -0.05)
        rows.append(row)
        store.record_cycle("bedroom", row, None)
    store.record_cycle("bedroom", GridRow(T0 + 1200 * 73, room_temperature=24.0), None)
    store.record_cycle("other", GridRow(T0, 1.0, 1.0, 1.0, 1.0, 1.0), None)
    store.close()
    out = tmp_path / "table.csv"
    assert main(["export", "--store", str(tmp_path / "store.sqlite"), "--room", "bedroom",
                 "--out", str(out)]) == 0
    table = read_measurement_table(out)
    assert len(table.time_s) == 73
    assert table.time_s[0] == T0 + 1200
    np.testing.assert_allclose(table.room_temperature_c[:72],
                               [r.room_temperature for r in rows], atol=5e-4)
    assert math.isnan(table.solar_irradiance_w_m2[-1])
    assert out.read_text().splitlines()[0] == (
        "timestamp,room_temperature,neighbor_temperature,ambient_temperature,"
        "solar_irradiance,heat_energy")


def test_export_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["export", "--store", str(tmp_path / "nope.sqlite"), "--room", "x",
                 "--out", str(tmp_path / "o.csv")]) == 2
    Store(tmp_path / "s.sqlite").close()
    assert main(["export", "--store", str(tmp_path / "s.sqlite"), "--room", "x",
                 "--out", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("icnn-mpc export: error: no readings of room 'x'")
