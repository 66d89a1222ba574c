"""A room's MPC model from artifact files: loaded, checked, and put on a horizon."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from models.control.decision import RoomModel
from models.control.horizon import build_horizon
from models.errors import ArtifactError, ConfigError
from models.icnn.artifact import load


def load_models(room: str, paths: Sequence[Path], steps: dict[int, int] | None,
                solver: str) -> RoomModel:
    """The horizon over the artifacts at ``paths`` (``steps``: steps per sampling time, None
    for the default of :func:`models.control.horizon.build_horizon`), checked: each convex
    along rollouts, one per sampling time. Raises ConfigError naming the room and the file."""
    networks = {}
    for path in paths:
        try:
            loaded = load(path)
        except (ArtifactError, OSError, ValueError) as exc:
            raise ConfigError(f"room {room}: model {path}: {exc}".splitlines()[0]) from None
        if not loaded.icnn.rollout_convex:
            raise ConfigError(f"room {room}: model {path} is a {loaded.icnn.name} network, "
                              "not convex along rollouts; the exact MPC needs one that is (the "
                              "'mpc', 'leak', 'stable' or 'mass' forms, or the armax baseline)")
        minutes = loaded.icnn.step_minutes
        if minutes in networks:
            raise ConfigError(f"room {room}: two models with a {minutes}-minute step")
        networks[minutes] = loaded.icnn
    try:
        horizon = build_horizon(networks, steps)
    except ConfigError as exc:
        raise ConfigError(f"room {room}: {exc}") from None
    return RoomModel(horizon, solver)
