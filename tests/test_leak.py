"""The leak forms and the linear baseline: convex, monotone and stable along rollouts.

Convexity and monotonicity are checked on what the MPC optimises over, the room temperature
after 3, 21 and 72 steps, jointly in the heat sequence and the initial temperature history:
Jensen on random pairs to 1e-9, and the exact Jacobian (torch autograd through the shared
rollout loop) non-negative everywhere, the stronger check, which catches the paper's "amos"
networks. Stability: the free response of the stable forms contracts by the proven factor from
any pair of states, and the linearisation has spectral radius below one at 100 random states,
where the paper's "mpc" network sits at exactly one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from models.errors import ArtifactError
from models.icnn import armax, artifact, multistep, stability, stepping, torch_factory
from models.icnn import torch_icnn as icnn
from models.icnn.armax import ArxModel
from models.icnn.leak import Leak
from models.icnn.model import StepModel
from models.icnn.network import ICNN
from models.icnn.rollout import Horizon, RolloutWindow
from models.icnn.schema import LEVELS, levels_mass

from form_cases import FORMS, random_form, random_window, scaling, simulate
from mpc_cases import random_network

STABLE = ("stable", "mass", "armax")


def batch_window(base: RolloutWindow, history: np.ndarray) -> RolloutWindow:
    n = history.shape[0]
    return RolloutWindow(
        start_s=np.repeat(base.start_s, n),
        room_history_c=history,
        neighbor_c=np.repeat(base.neighbor_c, n),
        ambient_c=np.repeat(base.ambient_c, n, axis=0),
        solar_w_m2=np.repeat(base.solar_w_m2, n, axis=0),
    )


# -- Jensen and monotonicity along rollouts --------------------------------------------------------
@pytest.mark.parametrize("steps", [3, 21, 72])
@pytest.mark.parametrize("variant", FORMS)
def test_rollout_is_convex_and_non_decreasing_in_heat_and_history(variant: str, steps: int) -> None:
    rng = np.random.default_rng(steps)
    model = random_form(variant, rng)
    hz = Horizon.from_segments([(model, steps)])
    base = random_window(hz, rng)
    n = 300
    h1 = base.room_history_c + rng.normal(0, 0.7, (n, base.room_history_c.shape[1]))
    h2 = base.room_history_c + rng.normal(0, 0.7, (n, base.room_history_c.shape[1]))
    q1, q2 = rng.uniform(-0.2, 0.0, (n, steps)), rng.uniform(-0.2, 0.0, (n, steps))
    lam = rng.uniform(0, 1, (n, 1))
    t1 = simulate(hz, batch_window(base, h1), q1)
    t2 = simulate(hz, batch_window(base, h2), q2)
    tm = simulate(hz, batch_window(base, lam * h1 + (1 - lam) * h2), lam * q1 + (1 - lam) * q2)
    assert np.all(np.isfinite(t1)) and np.abs(t1).max() < 1e3
    tol = 1e-9 * np.maximum(1.0, np.abs(tm))
    assert np.all(tm <= lam * t1 + (1 - lam) * t2 + tol)
    t_lo = simulate(hz, batch_window(base, np.minimum(h1, h2)), np.minimum(q1, q2))
    t_hi = simulate(hz, batch_window(base, np.maximum(h1, h2)), np.maximum(q1, q2))
    assert np.all(t_hi >= t_lo - tol)


# -- the exact Jacobian ----------------------------------------------------------------------------
def torch_advance(model: StepModel) -> object:
    """dT of ``model`` on torch features (B, F, 1) -> (B, 1), differentiable."""
    if isinstance(model, ArxModel):
        row, const = model.linear_form()
        row_t = torch.tensor(row, dtype=torch.float64)
        return lambda s, x: (x[..., 0] @ row_t + const)[..., None]
    assert isinstance(model, ICNN)
    module = torch_factory.from_numpy(model)
    return lambda s, x: module(x[..., 0])[0][..., None]


def rollout_jacobian(model: StepModel, steps: int, rng: np.random.Generator, n: int) -> np.ndarray:
    """d T_end / d (history, heat) of n random rollouts, shape (n, H + 1 + steps)."""
    hz = Horizon.from_segments([(model, steps)])
    base = random_window(hz, rng)
    history = torch.tensor(
        base.room_history_c + rng.normal(0, 0.7, (n, base.room_history_c.shape[1])),
        requires_grad=True,
    )
    heat = torch.tensor(rng.uniform(-0.2, 0.0, (n, steps)), requires_grad=True)
    w = batch_window(base, history.detach().numpy())
    known = torch.tensor(
        stepping.known_columns(hz.specs, w.start_s, w.ambient_c, w.solar_w_m2, w.neighbor_c)
    )
    ends = stepping.run_steps(
        hz.specs, known, history[..., None], heat[..., None], torch_advance(model)
    )
    ends[-1].sum().backward()
    assert history.grad is not None and heat.grad is not None
    return np.concatenate([history.grad.numpy(), heat.grad.numpy()], axis=1)


@pytest.mark.parametrize("steps", [3, 21, 72])
@pytest.mark.parametrize("variant", FORMS)
def test_exact_jacobian_is_non_negative(variant: str, steps: int) -> None:
    rng = np.random.default_rng(100 + steps)
    jac = rollout_jacobian(random_form(variant, rng), steps, rng, 200)
    assert jac.min() >= -1e-12, jac.min()
    assert jac[:, -steps:].max() > 0  # the heat does act


def test_jacobian_check_catches_the_amos_network() -> None:
    """Random-pair Jensen can miss it; the Jacobian finds negative slopes at once."""
    rng = np.random.default_rng(5)
    jac = rollout_jacobian(random_network("picnn", "amos", 20, rng), 3, rng, 200)
    assert jac.min() < -1e-6


@pytest.mark.parametrize("variant", FORMS)
def test_mpc_jacobian_in_the_heat_matches_autograd(variant: str) -> None:
    from models.control.mpc import MPCProblem, MPCSettings

    rng = np.random.default_rng(8)
    model = random_form(variant, rng)
    hz = Horizon.from_segments([(model, 4)])
    win = random_window(hz, rng)
    problem = MPCProblem(hz, win, np.full(4, -50.0), np.full(4, 80.0), MPCSettings())
    u = rng.uniform(-0.2, 0.0, 4)
    temperature, jac = problem.rollout_jacobian(u)
    np.testing.assert_allclose(temperature, simulate(hz, win, u[None, :])[0], rtol=0, atol=1e-12)
    heat = torch.tensor(u[None, :], requires_grad=True)
    known = torch.tensor(
        stepping.known_columns(hz.specs, win.start_s, win.ambient_c, win.solar_w_m2, win.neighbor_c)
    )
    hist = torch.tensor(win.room_history_c)[..., None]
    ends = stepping.run_steps(hz.specs, known, hist, heat[..., None], torch_advance(model))
    for s, end in enumerate(ends):
        (grad,) = torch.autograd.grad(end.sum(), heat, retain_graph=True)
        np.testing.assert_allclose(jac[s], grad.numpy()[0], rtol=1e-9, atol=1e-12)


# -- stability by construction ---------------------------------------------------------------------
def one_step_jacobian(model: StepModel, rng: np.random.Generator) -> np.ndarray:
    """d T_{k+1} / d (T_k .. T_{k-lags+1}) at a random state and context, shape (lags,)."""
    lags = model.schema.lags
    known = np.array(
        [*rng.uniform(0, 800, 3), *np.sin([1.0, 2.0]), rng.uniform(-5, 35), rng.uniform(18, 28)]
    )
    temps = 23.0 + rng.normal(0, 2.0, lags)
    return stability.one_step_jacobian(model, known, temps, float(temps[0]), rng.uniform(-0.2, 0))


@pytest.mark.parametrize("variant", STABLE)
def test_linearisation_has_spectral_radius_below_one_at_random_states(variant: str) -> None:
    rng = np.random.default_rng(21)
    model = random_form(variant, rng)
    for _ in range(100):
        row = one_step_jacobian(model, rng)
        assert row.min() >= -1e-12  # a non-negative companion matrix ...
        assert row.sum() < 1.0 - 1e-6  # ... whose row sums below one
        assert stability.spectral_radius(row) < 1.0


def test_the_paper_mpc_network_has_no_restoring_force() -> None:
    rng = np.random.default_rng(3)
    model = random_network("picnn", "mpc", 20, rng)
    for _ in range(20):
        row = one_step_jacobian(model, rng)
        assert row.sum() >= 1.0 - 1e-12 and stability.spectral_radius(row) >= 1.0 - 1e-9


@pytest.mark.parametrize("variant", ("stable", "mass"))
def test_free_response_contracts_by_the_proven_factor(variant: str) -> None:
    """|T - T'| after k windows is at most (1 - (1 - cap)(a + b))^k times the initial gap."""
    rng = np.random.default_rng(4)
    model = random_form(variant, rng)
    assert isinstance(model, ICNN) and model.leak is not None and model.leak.slope_cap is not None
    steps = 216  # 72 hours
    hz = Horizon.from_segments([(model, steps)])
    base = random_window(hz, rng)
    n = 50
    h1 = base.room_history_c + rng.normal(0, 0.5, (n, base.room_history_c.shape[1]))
    h2 = h1 + rng.uniform(-5.0, 5.0, h1.shape)
    q = rng.uniform(-0.2, 0.0, (n, steps))
    gap = np.abs(simulate(hz, batch_window(base, h1), q) - simulate(hz, batch_window(base, h2), q))
    gap0 = np.abs(h1 - h2).max(axis=1)
    rate = 1.0 - (1.0 - model.leak.slope_cap) * model.leak.restoring
    window = model.schema.lags
    k = np.arange(1, steps + 1)
    bound = gap0[:, None] * rate ** np.floor((k[None, :] - 1) / window + 1)
    assert np.all(gap <= bound + 1e-9)


def test_slope_bound_bounds_the_true_slope_and_the_projection_meets_it() -> None:
    rng = np.random.default_rng(6)
    model = random_form("stable", rng)
    assert isinstance(model, ICNN) and model.leak is not None
    bound = model.temperature_slope_bound()
    leak_row = model.leak.linear_row(model.schema)
    worst = 0.0
    for _ in range(300):
        row = one_step_jacobian(model, rng)
        row[0] -= 1.0
        # the network's part: the change minus the leak's (its slopes sum to -(a + b))
        worst = max(worst, row.sum() + model.leak.restoring)
    assert worst <= bound * (1 + 1e-9) and bound <= 0.5 * model.leak.restoring * (1 + 1e-9)
    assert leak_row.sum() == pytest.approx(-model.leak.restoring + 0.0)
    # torch: a network above the cap is scaled onto it, one inside is left alone
    a = icnn.Architecture.paper("picnn", "stable", 20, hidden=(6, 6))
    mean, std = scaling(LEVELS, 1)
    module = torch_factory.build(
        a, members=2, input_mean=mean, input_std=std / 50, output_scale_k=0.3
    )
    with torch.no_grad():
        before = module.temperature_slope_bound().clone()  # type: ignore[operator]
    module.project_()
    with torch.no_grad():
        after = module.temperature_slope_bound()  # type: ignore[operator]
        coefficients = module.leak_coefficients()  # type: ignore[operator]
    cap = 0.5 * (coefficients[:, 0] + coefficients[:, 1])
    assert torch.all(before > cap)
    torch.testing.assert_close(after, cap, rtol=1e-12, atol=0)
    weights = [w.detach().clone() for w in module.main_weights()]
    module.project_()
    for w0, w1 in zip(weights, module.main_weights(), strict=True):
        torch.testing.assert_close(w0, w1, rtol=0, atol=0)


def test_a_stable_model_above_its_cap_is_refused(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    model = random_form("stable", rng)
    assert isinstance(model, ICNN) and model.leak is not None
    path = artifact.save(tmp_path / "m.json", model)
    loaded = artifact.load(path).icnn
    x = np.random.default_rng(0).normal(0, 3, (50, LEVELS.n_features)) + 20
    np.testing.assert_array_equal(loaded.predict(x), model.predict(x))
    doc = artifact.to_document(model)
    doc["leak"]["coefficients"] = [c / 10 for c in doc["leak"]["coefficients"]]
    with pytest.raises(ArtifactError, match="slope bound"):
        artifact.from_document(doc)
    with pytest.raises(ArtifactError, match="sum below 1"):
        Leak(np.array([0.6, 0.5]))


# -- torch and numpy agree, artifacts round trip ---------------------------------------------------
@pytest.mark.parametrize("variant", ("leak", "stable", "mass"))
def test_torch_numpy_and_artifact_agree(variant: str, tmp_path: Path) -> None:
    a = icnn.Architecture.paper("picnn", variant, 20)  # type: ignore[arg-type]
    schema = a.schema
    assert schema == (levels_mass(20) if variant == "mass" else LEVELS)
    rng = np.random.default_rng(2)
    mean, std = scaling(schema, 1)
    module = torch_factory.build(
        a, members=2, input_mean=mean, input_std=std, output_scale_k=0.1, seed=3
    )
    module.project_()
    x = mean + std * rng.normal(0, 1, (100, schema.n_features))
    with torch.no_grad():
        out = module(torch.from_numpy(x)).numpy()
    for e in range(2):
        net = module.to_numpy(e)
        np.testing.assert_allclose(net.predict(x), out[e], rtol=0, atol=1e-12)
        stack = net.affine_stack(x[0])
        np.testing.assert_allclose(stack.predict(x[:1])[0], net.predict(x[:1])[0], atol=1e-12)
        loaded = artifact.load(artifact.save(tmp_path / f"{e}.json", net)).icnn
        np.testing.assert_array_equal(loaded.predict(x), net.predict(x))
    back = torch_factory.from_numpy([module.to_numpy(e) for e in range(2)])
    with torch.no_grad():
        np.testing.assert_allclose(back(torch.from_numpy(x)).numpy(), out, atol=1e-12)


def test_perturbation_of_a_linear_room_halves_when_the_analytic_decay_says() -> None:
    """Only an ambient pull a: the gap after k steps is 5 K (1 - a)^k exactly."""
    from rc_cases import rc_grid

    a = 0.05
    coefficients = np.zeros(len(armax.TERMS))
    coefficients[0] = a
    model = ArxModel(20, coefficients)
    grid = rc_grid(days=6)
    samples = multistep.rollout_samples(grid, 20, model.schema, 72)
    rows = np.arange(0, samples.size, 50)
    response = stability.perturbation_response(model, samples, rows, delta_k=5.0)
    k = np.arange(1, 73)
    expected = np.broadcast_to(5.0 * (1 - a) ** k[None, :], response.gap_k.shape)
    np.testing.assert_allclose(response.gap_k, expected, rtol=1e-9)
    steps = int(np.ceil(np.log(0.5) / np.log(1 - a)))  # first step at or below half
    np.testing.assert_allclose(response.halving_h, steps / 3.0, rtol=1e-12)
    one = multistep.rollout_samples(grid, 20, model.schema, 1)
    radii = stability.spectral_radii(model, one, rows)
    np.testing.assert_allclose(radii, 1 - a, rtol=1e-9)
