"""Random but well-posed MPC problems for the solver tests and the synthetic solver benchmark.

The networks are random "mpc" ICNNs (convex and non-decreasing along rollouts) whose scaling makes
the heat input matter: full cooling changes a 20-minute step by a few tenths of a kelvin. Comfort
bounds are placed relative to the rollouts with no heat and with full heat, so that a test knows
which bound is active and whether a plan inside the band exists.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from models.control.mpc import MPCProblem, MPCSettings
from models.icnn import features as ft
from models.icnn.network import ICNN, random_icnn
from models.icnn.rollout import Horizon, RolloutWindow

T0_S = 1467374400  # 2016-07-01 12:00 UTC
FEATURE_MEAN = np.array([200.0, 200.0, 200.0, 0.0, 0.0, 0.5, 3.0, 0.0, 0.0, 0.0, -0.2])
FEATURE_STD = np.array([250.0, 250.0, 250.0, 0.7, 0.7, 1.0, 4.0, 0.2, 0.2, 0.2, 0.2])


def random_network(arch: str, variant: str, step_minutes: int, rng: np.random.Generator) -> ICNN:
    periods = ft.periods_of(step_minutes)
    scale = np.sqrt(periods)
    std = FEATURE_STD.copy()
    std[6:10] *= 20.0 * scale  # weak feedback of the state: the random rollout stays bounded
    std[ft.HEAT_ENERGY_INDEX] = 0.2 * periods
    return random_icnn(
        arch,  # type: ignore[arg-type]
        variant,  # type: ignore[arg-type]
        rng,
        step_minutes=step_minutes,
        convex_index=ft.CONVEX_INDEX,
        context_index=ft.CONTEXT_INDEX,
        input_mean=FEATURE_MEAN,
        input_std=std,
        output_scale_k=0.1 * scale,
        beta_k=0.8 * scale,
    )


def random_pair_files(directory: Path, seed: int = 0, variant: str = "mpc") -> list[Path]:
    """A seeded random PICNN pair (20 and 180 minutes) saved as artifacts in ``directory``."""
    from models.icnn.artifact import save

    rng = np.random.default_rng(seed)
    paths = []
    for minutes in (20, 180):
        path = directory / f"m{minutes}-{variant}.json"
        save(path, random_network("picnn", variant, minutes, rng))
        paths.append(path)
    return paths


def horizon(arch: str, rng: np.random.Generator, n20: int = 3, n180: int = 2) -> Horizon:
    segments = [(random_network(arch, "mpc", 20, rng), n20)]
    if n180:
        segments.append((random_network(arch, "mpc", 180, rng), n180))
    return Horizon.from_segments(segments)


def window(hz: Horizon, rng: np.random.Generator, start_s: int = T0_S) -> RolloutWindow:
    h, f = hz.history_periods, hz.forecast_periods
    room = 23.5 + rng.normal(0.0, 0.5) + 0.02 * np.arange(h + 1) + rng.normal(0, 0.02, h + 1)
    ambient = 24.0 + rng.normal(0.0, 3.0) + np.sin(np.arange(h + f + 1) / 18.0)
    solar = np.clip(rng.normal(350.0, 200.0) + 100 * np.sin(np.arange(h + f) / 10.0), 0, None)
    return RolloutWindow(
        start_s=np.array([start_s], dtype=np.int64),
        room_history_c=room[None, :],
        neighbor_c=np.array([room[-1] + rng.normal(0.0, 0.5)]),
        ambient_c=ambient[None, :],
        solar_w_m2=solar[None, :],
    )


def banded_problem(
    hz: Horizon,
    win: RolloutWindow,
    *,
    upper_fraction: float | None,
    lower_fraction: float | None,
    settings: MPCSettings,
) -> tuple[MPCProblem, np.ndarray, np.ndarray]:
    """A problem whose bounds sit at ``fraction`` between the no-heat and full-heat rollouts.

    ``fraction = None`` puts that bound far out of reach. Returns the problem and the rollouts with
    no heat and with full heat (``u = bound`` in every step).
    """
    u_min, u_max = settings.input_bounds_kwh
    full = u_min if settings.mode == "cooling" else u_max
    probe = MPCProblem(hz, win, np.full(hz.n_steps, -100.0), np.full(hz.n_steps, 100.0), settings)
    t_none = probe.rollout(np.zeros(hz.n_steps))
    t_full = probe.rollout(np.full(hz.n_steps, full))
    lo_t, hi_t = np.minimum(t_none, t_full), np.maximum(t_none, t_full)
    upper = hi_t + 50.0 if upper_fraction is None else lo_t + upper_fraction * (hi_t - lo_t)
    lower = lo_t - 50.0 if lower_fraction is None else lo_t + lower_fraction * (hi_t - lo_t)
    return MPCProblem(hz, win, lower, upper, settings), t_none, t_full


def simulated_table(path: Path, start: str, days: int, seed: int) -> Path:
    """Write ``days`` of the simulated room at 20-minute rows to ``path`` via the command line."""
    from service.cli import main

    argv = ["simulate-data", "--out", str(path), "--start", start, "--days", str(days)]
    assert main([*argv, "--seed", str(seed), "--resolution-minutes", "20"]) == 0
    return path


def problem_document(problem: MPCProblem) -> dict[str, object]:
    """An MPC problem as JSON-able data: its networks (artifact documents), state and band."""
    from dataclasses import asdict

    from models.icnn.artifact import to_document

    networks: dict[str, object] = {}
    for step in problem.horizon.steps:
        networks.setdefault(str(step.model.step_minutes), to_document(step.model))
    w = problem.window
    return {
        "networks": networks,
        "steps": [step.model.step_minutes for step in problem.horizon.steps],
        "window": {
            "start_s": w.start_s.tolist(),
            "room_history_c": w.room_history_c.tolist(),
            "neighbor_c": w.neighbor_c.tolist(),
            "ambient_c": w.ambient_c.tolist(),
            "solar_w_m2": w.solar_w_m2.tolist(),
        },
        "lower_c": problem.lower_c.tolist(),
        "upper_c": problem.upper_c.tolist(),
        "settings": asdict(problem.settings),
    }


def problem_from_document(doc: dict) -> MPCProblem:  # type: ignore[type-arg]
    """The problem ``problem_document`` wrote."""
    import itertools

    from models.icnn.artifact import from_document

    nets = {int(k): from_document(v)[0] for k, v in doc["networks"].items()}
    segments = [(nets[m], len(list(g))) for m, g in itertools.groupby(doc["steps"])]
    w = doc["window"]
    win = RolloutWindow(
        start_s=np.array(w["start_s"], dtype=np.int64),
        room_history_c=np.array(w["room_history_c"]),
        neighbor_c=np.array(w["neighbor_c"]),
        ambient_c=np.array(w["ambient_c"]),
        solar_w_m2=np.array(w["solar_w_m2"]),
    )
    return MPCProblem(
        Horizon.from_segments(segments),
        win,
        np.array(doc["lower_c"]),
        np.array(doc["upper_c"]),
        MPCSettings(**doc["settings"]),
    )
