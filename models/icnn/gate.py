"""The candidate gate: a model goes live only if it predicts held-out days better than the rivals.

A candidate (one step model) is rolled out from measured starts over the last days of the data,
which its fit did not see, with the measured heat and weather, and scored by the RMSE of the
room temperature at 1 h, 6 h and 24 h after the start, where its step divides the horizon. Its
rivals are scored on the same starts: persistence (the room stays at its start temperature)
and, where there is one, the room's current model of the same step. The candidate passes a
horizon when its RMSE is at most ``1 - persistence_margin`` times persistence's and at most
``1 - current_margin`` times the current model's; it is accepted when it passes every horizon
it was scored at, and it must be scored at 6 h (the MPC plans about 7 hours). The report keeps
every figure, accepted or not. Numpy only: the gate runs where ``serve`` runs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.icnn import windows
from models.icnn.features import BaseGrid
from models.icnn.model import StepModel
from models.timebase import BASE_PERIOD_S, SECONDS_PER_DAY

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: the horizons scored, h
HORIZONS_H: tuple[int, ...] = (1, 6, 24)
#: the horizon every accepted candidate must have been scored at, h
REQUIRED_HORIZON_H = 6


@dataclass(frozen=True)
class GateSettings:
    """The gate's rule (module docstring).

    holdout_days : the last days of the data, kept out of the fit and scored, d (> 0)
    persistence_margin : share by which a candidate's RMSE must be below persistence's
    current_margin : share by which it must be below the current model's
    max_starts : at most this many rollouts per horizon, evenly spaced over the held-out days
    """

    holdout_days: float = 2.0
    persistence_margin: float = 0.10
    current_margin: float = 0.05
    max_starts: int = 300

    def __post_init__(self) -> None:
        if not self.holdout_days > 0:
            raise ValueError(f"gate: holdout_days must be > 0, got {self.holdout_days}")
        for name in ("persistence_margin", "current_margin"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise ValueError(f"gate: {name} must be in [0, 1), got {value}")
        if self.max_starts < 1:
            raise ValueError(f"gate: max_starts must be >= 1, got {self.max_starts}")

    def holdout_mask(self, grid: BaseGrid) -> BoolArray:
        """The grid points of the held-out days (the last ``holdout_days`` of ``grid``)."""
        n = len(grid)
        periods = round(self.holdout_days * SECONDS_PER_DAY / BASE_PERIOD_S)
        return np.arange(n) >= n - periods


@dataclass(frozen=True)
class HorizonScore:
    """One horizon's figures, RMSE in K over ``rollouts`` common starts (None: no rival)."""

    horizon_h: int
    rollouts: int
    candidate_rmse_k: float
    persistence_rmse_k: float
    current_rmse_k: float | None
    passed: bool


@dataclass(frozen=True)
class GateReport:
    """The verdict on one candidate with every figure it rests on."""

    accepted: bool
    reason: str
    step_minutes: int
    holdout_start_s: int
    holdout_end_s: int
    scores: tuple[HorizonScore, ...]

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["scores"] = [asdict(s) for s in self.scores]
        return out


def _ends(model: StepModel, grid: BaseGrid, steps: int, first_index: int
          ) -> tuple[NDArray[np.int64], Array, Array, Array]:
    """(start index, predicted, measured, start temperature) of every complete rollout of
    ``steps`` steps starting at or after grid index ``first_index`` (its history may lie
    before: the fit saw those readings as inputs, never as targets to predict)."""
    chosen = windows.rollout_samples(grid, model.step_minutes, model.schema, steps,
                                     starts=np.arange(first_index, len(grid)))
    if chosen.size == 0:
        empty = np.zeros(0)
        return np.zeros(0, dtype=np.int64), empty, empty, empty
    predicted = windows.simulate(chosen, model.predict)[:, -1]
    return chosen.start_index, predicted, chosen.target_c[:, -1], chosen.history_c[:, -1]


def _rmse(x: Array) -> float:
    return float(np.sqrt(np.mean(x**2)))


def judge(candidate: StepModel, grid: BaseGrid, settings: GateSettings | None = None,
          current: StepModel | None = None) -> GateReport:
    """The gate's verdict on ``candidate`` over the held-out days of ``grid`` (module
    docstring); ``current``, the room's model of the same step, or None. ValueError when
    ``current`` has another step."""
    settings = settings or GateSettings()
    if current is not None and current.step_minutes != candidate.step_minutes:
        raise ValueError(f"gate: the current model's step ({current.step_minutes} min) is not "
                         f"the candidate's ({candidate.step_minutes} min)")
    held = np.flatnonzero(settings.holdout_mask(grid))
    first_index = int(held[0]) if held.size else len(grid)
    start_s = grid.start_s + first_index * BASE_PERIOD_S
    end_s = grid.start_s + (len(grid) - 1) * BASE_PERIOD_S
    scores: list[HorizonScore] = []
    for horizon_h in HORIZONS_H:
        minutes = 60 * horizon_h
        if minutes % candidate.step_minutes:
            continue
        steps = minutes // candidate.step_minutes
        starts, predicted, measured, first = _ends(candidate, grid, steps, first_index)
        if current is not None:
            c_starts, c_predicted, _, _ = _ends(current, grid, steps, first_index)
            common = np.intersect1d(starts, c_starts)
            keep = np.isin(starts, common)
            starts, predicted, measured, first = (starts[keep], predicted[keep], measured[keep],
                                                  first[keep])
            c_predicted = c_predicted[np.isin(c_starts, common)]
        if starts.size == 0:
            continue
        pick = windows.evenly_spaced(starts.size, settings.max_starts)
        error = predicted[pick] - measured[pick]
        candidate_rmse = _rmse(error)
        persistence_rmse = _rmse(first[pick] - measured[pick])
        current_rmse = None if current is None else _rmse(c_predicted[pick] - measured[pick])
        passed = (candidate_rmse <= (1.0 - settings.persistence_margin) * persistence_rmse
                  and (current_rmse is None
                       or candidate_rmse <= (1.0 - settings.current_margin) * current_rmse))
        scores.append(HorizonScore(horizon_h, int(pick.size), round(candidate_rmse, 4),
                                   round(persistence_rmse, 4),
                                   None if current_rmse is None else round(current_rmse, 4),
                                   passed))
    return GateReport(*_verdict(scores, settings), candidate.step_minutes, start_s, end_s,
                      tuple(scores))


def _verdict(scores: Sequence[HorizonScore], settings: GateSettings) -> tuple[bool, str]:
    horizons = [s.horizon_h for s in scores]
    if REQUIRED_HORIZON_H not in horizons:
        return False, (f"rejected: no {REQUIRED_HORIZON_H} h rollout in the held-out "
                       f"{settings.holdout_days:g} days")
    failed = [s for s in scores if not s.passed]
    if failed:
        parts = []
        for s in failed:
            rival = f"persistence {s.persistence_rmse_k:.3f} K"
            if s.current_rmse_k is not None:
                rival += f", current {s.current_rmse_k:.3f} K"
            parts.append(f"{s.horizon_h} h: {s.candidate_rmse_k:.3f} K against {rival}")
        return False, "rejected: " + "; ".join(parts)
    figures = ", ".join(f"{s.horizon_h} h {s.candidate_rmse_k:.3f} K" for s in scores)
    return True, f"accepted: RMSE {figures}, every horizon inside the margins"
