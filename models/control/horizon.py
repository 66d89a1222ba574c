"""The MPC horizon and the panel capacity: the paper's defaults, shared by the controller and the
benchmarks.

Horizon: the paper's 7 hours are 3 steps of the 20-minute model followed by 2 steps of the
180-minute model (move blocking). The paper needs the second model because its 20-minute networks
drift within hours (no restoring force: a 6-hour rollout of 18 steps is an order of magnitude
worse than 2 steps of the 180-minute model). A 20-minute model that stays accurate over the whole
horizon (the stable leak forms, the linear baseline; ``cv`` reports its 6h and 24h errors) can
carry the horizon alone: ``ONE_MODEL_STEPS`` (21 x 20 min = 7 h) or ``{20: 72}`` (24 h, for
pre-cooling), one decision per 20 minutes.

Capacity: where a site does not state it, the largest heat the panels delivered in one 20-minute
period of the data, in the mode's direction, so that the models are never asked to extrapolate
beyond what they were trained on.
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

    Parameters
    ----------
    heat_energy_kwh : shape (N,), heat per base period, kWh, negative when cooling (NaN ignored)
    mode : "cooling" or "heating"

    Raises
    ------
    ConfigError
        The data hold no energy in the mode's direction.
    """
    heat = heat_energy_kwh[np.isfinite(heat_energy_kwh)]
    delivered = -heat.min(initial=0.0) if mode == "cooling" else heat.max(initial=0.0)
    if not delivered > 0:
        raise ConfigError(f"the data hold no {mode} energy; state the capacity (max_heat_kwh)")
    return float(delivered)
