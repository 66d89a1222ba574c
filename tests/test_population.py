"""A slice of the room population in the suite: the exact solver on rooms it was not tuned on.

The whole population (20 rooms, 1,000 problems) is ``benchmarks/bench_population.py``; here three
of its rooms, with two weeks of data, fewer epochs and six states each, so that a regression of
the solver on an unusual room shows in every run. Each state is solved by the default solver,
COBYLA and the brute-force check, and the claims are those of the benchmark.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from models.control.solver_population import run_room
from models.room.population import draw_rooms

from reference_weather import PAYERNE, WEATHER_DIR, reference_file

EPOCHS = {20: 4, 180: 8}


def slice_rooms() -> list:  # type: ignore[type-arg]
    rooms = draw_rooms(20, seed=0)
    by_name = {r.name: r for r in rooms}
    return [
        # light, large windows, auto change-over, synthetic weather: a winter fortnight (heating)
        replace(by_name["room00"], start="2021-01-05", days=15.0),
        # light, panels that only cool and are undersized, synthetic weather: a summer fortnight
        replace(by_name["room03"], start="2021-06-20", days=15.0),
        # strong coupling, undersized panels, Payerne's measured June
        replace(by_name["room02"], days=15.0),
    ]


@pytest.mark.slow
@pytest.mark.parametrize("index", range(3))
def test_population_slice_claims_hold(index: int, tmp_path: Path) -> None:
    room = slice_rooms()[index]
    if room.climate == "payerne":
        reference_file(PAYERNE)
    result = run_room(room, WEATHER_DIR, tmp_path, states=6, epochs=EPOCHS, brute_samples=3000)
    cases = result["cases"]
    assert len(cases) == 6
    for case in cases:
        where = (room.name, case["mode"], case["start_index"], case["message"])
        assert case["status"] == "optimal", where
        assert not case["worse_than_cobyla"], (where, case["cost"], case["cobyla"])
        assert not case["worse_than_brute_force"], (where, case["cost"], case["brute_force"])
        assert case["optimal_confirmed"], where
        assert case["gap"] <= 1e-6 * abs(case["cost"]) + 1e-9, where
