"""The MPC horizon and the panel capacity: the paper's defaults, shared by the controller and the
benchmarks.

Horizon: by default the paper's 7 hours, 3 steps of the 20-minute model and 2 of the 180-minute
model (:data:`PAPER_STEPS`, move blocking); a 20-minute model accurate over the whole horizon
(the stable forms, the linear baseline) can carry it alone (:data:`ONE_MODEL_STEPS`, or
``{20: 72}`` for 24 h), one decision per 20 minutes. Capacity, where a site does not state it:
the largest heat the panels delivered in one 20-minute period of the data, in the mode's
direction, so that the models are never asked to extrapolate.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

from models.errors import ConfigError
from models.icnn.model import StepModel
from models.icnn.rollout import Horizon

#: steps per model sampling time (minutes) of the paper's horizon: 3 x 20 min + 2 x 180 min
PAPER_STEPS: dict[int, int] = {20: 3, 180: 2}
#: the paper's 7 hours with the 20-minute model alone: 21 steps of 20 minutes
ONE_MODEL_STEPS: dict[int, int] = {20: 21}


def parse_steps(text: str) -> dict[int, int]:
    """``"20:3,180:2"`` -> ``{20: 3, 180: 2}`` (sampling minutes -> number of steps)."""
    try:
        steps = {int(k): int(v) for k, v in (part.split(":") for part in text.split(","))}
    except ValueError:
        raise ConfigError(f"steps: expected e.g. '20:3,180:2', got {text!r}") from None
    if not steps or any(n < 0 for n in steps.values()) or sum(steps.values()) == 0:
        raise ConfigError(f"steps: expected non-negative counts, at least one step; got {text!r}")
    return steps


def build_horizon(
    models: Mapping[int, StepModel], steps: Mapping[int, int] | None = None
) -> Horizon:
    """The horizon over ``models`` (sampling minutes -> network), shorter steps first.

    ``steps`` gives the number of steps per sampling time; by default the paper's counts
    (:data:`PAPER_STEPS`, 3 for a sampling time it does not name). Naming one sampling time
    only gives a horizon of one model (:data:`ONE_MODEL_STEPS`, or e.g. ``{20: 72}``); the
    other models are then not used.
    """
    chosen = dict(steps) if steps is not None else {m: PAPER_STEPS.get(m, 3) for m in models}
    missing = sorted(set(chosen) - set(models))
    if missing:
        raise ConfigError(f"steps name {missing} min but no model has that sampling time")
    try:
        return Horizon.from_segments([(models[m], chosen[m]) for m in sorted(chosen)])
    except ValueError as exc:
        raise ConfigError(f"horizon: {exc}") from None


def capacity_from_data(heat_energy_kwh: NDArray[np.float64], mode: str) -> float:
    """Panel capacity, kWh per 20-minute period: the most delivered in one period of the data.

    heat_energy_kwh : shape (N,), heat per base period, kWh, negative when cooling (NaN ignored);
    mode : "cooling" or "heating". Raises ConfigError when the data hold no energy in the mode's
    direction.
    """
    heat = heat_energy_kwh[np.isfinite(heat_energy_kwh)]
    delivered = -heat.min(initial=0.0) if mode == "cooling" else heat.max(initial=0.0)
    if not delivered > 0:
        raise ConfigError(f"the data hold no {mode} energy; state the capacity (max_heat_kwh)")
    return float(delivered)
