"""The real weather files of ``../shared/data/weather``, read where they lie (never copied here)."""

from __future__ import annotations

from pathlib import Path

import pytest

WEATHER_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "weather"
PAYERNE = WEATHER_DIR / "payerne_bsrn_2016-06_1min.csv"
BASEL = WEATHER_DIR / "basel_typical_year_1h.csv"


def reference_file(path: Path) -> Path:
    """``path``, or skip the test with the reason when the reference data are not beside us."""
    if not path.is_file():
        pytest.skip(f"reference weather file {path} is not available")
    return path
