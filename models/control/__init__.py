"""The MPC of a room: comfort band, problem, solvers behind one call, the decision step, the
oracle, the comfort watchdog and the offset correction.

The layers: a :class:`ComfortBand` and a model give an :class:`MPCProblem` (data); any solver
of :data:`SOLVERS` answers it through :func:`solve` with an immutable :class:`MPCSolution`;
:func:`decide` turns a :class:`Snapshot` of the room into a :class:`Decision` (a duty and
what decided it, :class:`DecisionKind`). :func:`solve_oracle` plans the same problem on the true
room. Nothing here imports torch. Each name is imported on first use: importing one module of
the package does not import the others (the solvers bring scipy).
"""

# ruff: noqa: F401  (the TYPE_CHECKING imports give the lazy names their types)
from __future__ import annotations

from typing import TYPE_CHECKING

from models.exports import lazy_exports

if TYPE_CHECKING:
    from models.control.comfort import DEFAULT_PLANNING_MARGIN_K, ComfortBand
    from models.control.decision import (
        FALLBACK_KINDS,
        Decision,
        DecisionKind,
        DecisionSettings,
        GridHistory,
        Plan,
        RoomModel,
        Snapshot,
        band_excursion,
        decide,
        one_step_prediction,
        safety_floor,
    )
    from models.control.horizon import PAPER_STEPS, build_horizon, capacity_from_data, parse_steps
    from models.control.mpc import (
        Certificate,
        MPCProblem,
        MPCSettings,
        MPCSolution,
        SolveStatus,
        no_plan,
        solution_from_plan,
    )
    from models.control.offset import OffsetCorrection, OneStepPrediction
    from models.control.oracle import OracleProblem, OracleSolution, solve_oracle
    from models.control.solvers import DEFAULT_SOLVER, SOLVERS, solve
    from models.control.watchdog import ComfortWatchdog, MpcCycle

#: every public name and the module that defines it, imported on first use
_EXPORTS: dict[str, str] = {
    "DEFAULT_PLANNING_MARGIN_K": "models.control.comfort",
    "ComfortBand": "models.control.comfort",
    "FALLBACK_KINDS": "models.control.decision",
    "Decision": "models.control.decision",
    "DecisionKind": "models.control.decision",
    "DecisionSettings": "models.control.decision",
    "GridHistory": "models.control.decision",
    "Plan": "models.control.decision",
    "RoomModel": "models.control.decision",
    "Snapshot": "models.control.decision",
    "band_excursion": "models.control.decision",
    "decide": "models.control.decision",
    "one_step_prediction": "models.control.decision",
    "safety_floor": "models.control.decision",
    "PAPER_STEPS": "models.control.horizon",
    "build_horizon": "models.control.horizon",
    "capacity_from_data": "models.control.horizon",
    "parse_steps": "models.control.horizon",
    "Certificate": "models.control.mpc",
    "MPCProblem": "models.control.mpc",
    "MPCSettings": "models.control.mpc",
    "MPCSolution": "models.control.mpc",
    "SolveStatus": "models.control.mpc",
    "no_plan": "models.control.mpc",
    "solution_from_plan": "models.control.mpc",
    "OffsetCorrection": "models.control.offset",
    "OneStepPrediction": "models.control.offset",
    "OracleProblem": "models.control.oracle",
    "OracleSolution": "models.control.oracle",
    "solve_oracle": "models.control.oracle",
    "DEFAULT_SOLVER": "models.control.solvers",
    "SOLVERS": "models.control.solvers",
    "solve": "models.control.solvers",
    "ComfortWatchdog": "models.control.watchdog",
    "MpcCycle": "models.control.watchdog",
}
__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
