"""Tests of models.icnn.torch_icnn: torch networks, their numpy twins, convexity and monotonicity.

The convexity checks are on the quantity the MPC optimises over: the room temperature after
1, 3 and 21 rollout steps, as a function of the heat sequence and of the initial room
temperature history (the convex state), jointly.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from models.icnn import features as ft
from models.icnn import rollout, torch_factory, training
from models.icnn import torch_icnn as icnn
from models.icnn.features import BaseGrid
from models.icnn.network import ICNN, random_icnn

NETWORKS = [("ficnn", "mpc"), ("ficnn", "amos"), ("picnn", "mpc"), ("picnn", "amos")]
MEAN = np.array([200, 200, 200, 0, 0, 0, 7, 0, 0, 0, -0.2])
STD = np.array([150, 150, 150, 0.7, 0.7, 0.5, 3, 0.1, 0.1, 0.1, 0.2])
#: scaling for the rollout checks: random networks with STD and output scales of 0.1 feed
#: their predictions back with a gain above 1 and blow up to 1e17 K within 21 steps, which
#: would make the check meaningless; with these they stay within tens of degrees
ROLLOUT_STD = np.array([150, 150, 150, 0.7, 0.7, 0.5, 5, 1.0, 1.0, 1.0, 0.2])
ROLLOUT_SCALE_K = 0.01
START_S = 1748736000


def indices(arch: str) -> tuple[tuple[int, ...], tuple[int, ...]]:
    if arch == "ficnn":
        return tuple(range(ft.N_FEATURES)), ()
    return ft.CONVEX_INDEX, ft.CONTEXT_INDEX


def numpy_net(arch: str, variant: str, seed: int, std: np.ndarray = STD, **kw: object) -> ICNN:
    convex, context = indices(arch)
    return random_icnn(
        arch,  # type: ignore[arg-type]
        variant,  # type: ignore[arg-type]
        np.random.default_rng(seed),
        convex_index=convex,
        context_index=context,
        input_mean=MEAN,
        input_std=std,
        **kw,  # type: ignore[arg-type]
    )


def random_grid(rng: np.random.Generator, n: int = 400) -> BaseGrid:
    return BaseGrid(
        start_s=START_S,
        room_temperature_c=23.0 + np.cumsum(rng.normal(0, 0.05, n)),
        neighbor_temperature_c=23.0 + rng.normal(0, 0.5, n),
        ambient_temperature_c=16.0 + 6 * np.sin(np.arange(n) * 2 * np.pi / 72),
        solar_irradiance_w_m2=np.clip(400 * np.sin(np.arange(n) * 2 * np.pi / 72), 0, None),
        heat_energy_kwh=-np.abs(rng.normal(0.15, 0.1, n)),
    )


# -- torch and numpy agree ------------------------------------------------------------------------
@pytest.mark.parametrize(("arch", "variant"), NETWORKS)
def test_torch_and_numpy_predictions_agree(arch: str, variant: str) -> None:
    rng = np.random.default_rng(0)
    a = icnn.Architecture.paper(arch, variant, 20)  # type: ignore[arg-type]
    module = torch_factory.build(
        a,
        members=3,
        input_mean=MEAN + rng.normal(0, 0.1, (3, 11)),
        input_std=STD * rng.uniform(0.5, 2.0, (3, 11)),
        output_scale_k=np.array([0.05, 0.1, 0.3]),
        seed=1,
    )
    x = MEAN + STD * rng.normal(0, 2, (200, 11))
    with torch.no_grad():
        out = module(torch.from_numpy(x)).numpy()
    for e in range(3):
        net = module.to_numpy(e)
        assert (net.arch, net.variant, net.step_minutes, net.beta_k) == (arch, variant, 20, 0.8)
        np.testing.assert_allclose(net.predict(x), out[e], rtol=0, atol=1e-6)
        assert np.max(np.abs(net.predict(x) - out[e])) < 1e-12  # in practice: rounding only


@pytest.mark.parametrize(("arch", "variant"), NETWORKS)
def test_from_numpy_is_the_inverse_of_to_numpy(arch: str, variant: str) -> None:
    nets = [numpy_net(arch, variant, s, hidden=(7, 5, 3)) for s in range(2)]
    module = torch_factory.from_numpy(nets)
    x = MEAN + STD * np.random.default_rng(3).normal(0, 1, (50, 11))
    with torch.no_grad():
        out = module(torch.from_numpy(x)).numpy()
    for e, net in enumerate(nets):
        np.testing.assert_allclose(out[e], net.predict(x), rtol=0, atol=1e-12)
        back = module.to_numpy(e)
        for name in net.layers.__dataclass_fields__:
            for w0, w1 in zip(getattr(net.layers, name), getattr(back.layers, name), strict=True):
                np.testing.assert_array_equal(w0, w1)
        np.testing.assert_array_equal(back.predict(x), net.predict(x))


def test_table_1_defaults_and_layer_count() -> None:
    a20 = icnn.Architecture.paper("picnn", "mpc", 20)
    a180 = icnn.Architecture.paper("ficnn", "amos", 180)
    assert (a20.hidden, a20.beta_k, a20.epochs) == ((9, 9, 9, 9), 0.8, 20)
    assert (a180.hidden, a180.beta_k, a180.epochs) == ((8, 8, 8, 8), 12.0, 40)
    net = torch_factory.build(a20).to_numpy()
    # "4 layers" = 4 hidden layers + the output layer
    assert [b.shape[0] for b in net.layers.b] == [9, 9, 9, 9, 1]
    with pytest.raises(ValueError, match="Table 1"):
        icnn.Architecture.paper("picnn", "mpc", 60)
    assert icnn.Architecture.paper("picnn", "mpc", 60, hidden=(4,), beta_k=1, epochs=2).hidden


# -- constraints and initialisation ---------------------------------------------------------------
@pytest.mark.parametrize(("arch", "variant"), NETWORKS)
def test_projection_keeps_the_constraints(arch: str, variant: str) -> None:
    module = torch_factory.build(icnn.Architecture.paper(arch, variant, 20))  # type: ignore[arg-type]
    opt = torch.optim.Adam(module.parameters(), lr=0.5)
    x = torch.randn(64, 11, dtype=torch.float64)
    for _ in range(5):
        loss = module(x).sum()  # gradient pushes every weight down
        opt.zero_grad()
        loss.backward()
        opt.step()
        module.project_()
    assert module.constraint_violation() == 0.0
    net = module.to_numpy()  # network.ICNN re-checks the constraints
    assert net.constraint_violation() == 0.0
    assert any(np.any(w == 0.0) for w in net.layers.wz[1:])  # projection gives exact zeros
    wy_min = min(float(w.min()) for w in net.layers.wy)
    assert (wy_min >= 0.0) if variant == "mpc" else (wy_min < 0.0)


@pytest.mark.parametrize(("arch", "variant"), NETWORKS)
def test_output_starts_in_the_active_region(arch: str, variant: str) -> None:
    a = icnn.Architecture.paper(arch, variant, 180)  # type: ignore[arg-type]
    module = torch_factory.build(a, input_mean=MEAN, input_std=STD, output_scale_k=0.4, seed=2)
    x = torch.from_numpy(MEAN + STD * np.random.default_rng(4).normal(0, 1, (500, 11)))
    with torch.no_grad():
        assert torch.all(module.output_preactivation(x) > 0.0)
        target = torch.full((500,), -0.3, dtype=torch.float64)
        module.calibrate_output_(x, target)
        assert float(module(x).mean()) == pytest.approx(-0.3, abs=1e-9)
        assert torch.all(module.output_preactivation(x) > 0.0)


# -- convexity along rollouts ---------------------------------------------------------------------
def jensen_gaps(
    net: ICNN,
    grid: BaseGrid,
    steps: int,
    rng: np.random.Generator,
    pairs: int = 200,
    history_sd_k: float = 0.3,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Largest and smallest f(mid) - (theta f(a) + (1 - theta) f(b)) per step, largest |f|.

    a, b are (heat sequence, initial room temperature history) pairs; f is the room
    temperature at the end of each rollout step. For a PICNN the neighbour temperature moves
    with the current room temperature, so that the context input room_minus_neighbor stays
    fixed: the perturbation is of the convex state only (a PICNN is not convex in its context).
    """
    horizon = rollout.Horizon.from_segments([(net, steps)])
    start = rollout.valid_starts(grid, horizon)
    base = rollout.RolloutWindow.from_grid(grid, horizon, np.full(pairs, start[len(start) // 2]))
    shape = base.room_history_c.shape
    q = [rng.uniform(-0.6, 0.3, (pairs, steps)) for _ in range(2)]
    hist = [base.room_history_c + rng.normal(0, history_sd_k, shape) for _ in range(2)]
    theta = rng.uniform(0, 1, (pairs, 1))

    def f(q_: np.ndarray, h_: np.ndarray) -> np.ndarray:
        shift = h_[:, -1] - base.room_history_c[:, -1] if net.arch == "picnn" else 0.0
        window = dataclasses.replace(base, room_history_c=h_, neighbor_c=base.neighbor_c + shift)
        return rollout.rollout(horizon, window, q_).room_temperature_c

    fa, fb = f(q[0], hist[0]), f(q[1], hist[1])
    fm = f(theta * q[0] + (1 - theta) * q[1], theta * hist[0] + (1 - theta) * hist[1])
    gap = fm - (theta * fa + (1 - theta) * fb)
    return gap.max(axis=0), gap.min(axis=0), np.abs(np.stack([fa, fb, fm])).max(axis=(0, 1))


CHECKED_STEPS = (1, 3, 21)


def assert_convex(net: ICNN, grid: BaseGrid, rng: np.random.Generator) -> float:
    """Assert Jensen after 1, 3 and 21 steps; return the most negative gap (the curvature)."""
    worst, best, size = jensen_gaps(net, grid, max(CHECKED_STEPS), rng)
    assert size.max() < 1e4  # values stay moderate, so rounding stays far below 1e-9 K
    for k in CHECKED_STEPS:
        assert worst[k - 1] <= 1e-9, (k, worst[k - 1])
    return float(best.min())


@pytest.mark.parametrize("arch", ["ficnn", "picnn"])
def test_mpc_random_networks_are_convex_over_rollouts(arch: str) -> None:
    rng = np.random.default_rng(100)
    curvature = []
    for seed in range(6):
        net = numpy_net(arch, "mpc", seed, ROLLOUT_STD, output_scale_k=ROLLOUT_SCALE_K, beta_k=0.5)
        curvature.append(assert_convex(net, random_grid(rng), rng))
    # most of these functions are clearly curved, so the check is not vacuous
    assert sum(c < -1e-3 for c in curvature) >= 4, curvature


def test_torch_initialised_mpc_networks_are_convex_over_rollouts() -> None:
    rng = np.random.default_rng(7)
    for arch in ("ficnn", "picnn"):
        a = icnn.Architecture.paper(arch, "mpc", 20)  # type: ignore[arg-type]
        net = torch_factory.build(
            a, input_mean=MEAN, input_std=ROLLOUT_STD, output_scale_k=ROLLOUT_SCALE_K, seed=3
        )
        assert_convex(net.to_numpy(), random_grid(rng), rng)


@pytest.fixture(scope="module")
def trained_mpc_networks() -> dict[str, ICNN]:
    """Small ficnn-mpc and picnn-mpc fitted for a few epochs to synthetic data."""
    torch.set_num_threads(1)
    rng = np.random.default_rng(11)
    n = 1500
    room = np.empty(n)
    room[0] = 23.0
    ambient = 16.0 + 6 * np.sin(np.arange(n) * 2 * np.pi / 72)
    solar = np.clip(400 * np.sin(np.arange(n) * 2 * np.pi / 72), 0, None)
    heat = -np.abs(rng.normal(0.15, 0.1, n))
    for k in range(n - 1):
        room[k + 1] = room[k] + 0.05 * (ambient[k] - room[k]) + 0.001 * solar[k] + heat[k]
    grid = BaseGrid(START_S, room, np.full(n, 23.0), ambient, solar, heat)
    samples = ft.training_samples(grid, 20)
    out = {}
    for arch in ("ficnn", "picnn"):
        result = training.fit(samples, arch, "mpc", 20, epochs=3, hidden=(6, 6, 6), seed=1)  # type: ignore[arg-type]
        out[arch] = result.icnn
    return out


@pytest.mark.parametrize("arch", ["ficnn", "picnn"])
def test_trained_mpc_networks_are_convex_over_rollouts(
    arch: str, trained_mpc_networks: dict[str, ICNN]
) -> None:
    rng = np.random.default_rng(12)
    net = trained_mpc_networks[arch]
    assert net.variant == "mpc" and net.constraint_violation() == 0.0
    assert_convex(net, random_grid(rng), rng)


@pytest.mark.parametrize("arch", ["ficnn", "picnn"])
def test_amos_networks_violate_convexity_over_several_steps(arch: str) -> None:
    """The paper's motivating example: one-step convex networks, composed, are not convex."""
    rng = np.random.default_rng(21)
    grid = random_grid(rng)
    found = None
    for seed in range(40):
        net = numpy_net(arch, "amos", seed, output_scale_k=0.3, beta_k=0.5, hidden=(5, 5))
        one_step, _, _ = jensen_gaps(net, grid, 1, rng)
        assert one_step[0] <= 1e-9  # one step: convex, as Amos et al. guarantee
        gaps, _, size = jensen_gaps(net, grid, 3, rng)
        assert size.max() < 1e3
        if gaps[1:].max() > 1e-6:
            found = (seed, float(gaps[1:].max()))
            break
    assert found is not None, "no Jensen violation found for amos networks over 2-3 steps"


# -- monotonicity ---------------------------------------------------------------------------------
def monotone_pairs(arch: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    convex, _ = indices(arch)
    x = MEAN + STD * rng.normal(0, 1.5, (2000, 11))
    step = np.zeros_like(x)
    step[:, list(convex)] = np.abs(rng.normal(0, 1, (2000, len(convex)))) * STD[list(convex)]
    step *= rng.uniform(0, 1, (2000, 1)) < 0.5  # some pairs move a single coordinate
    single = rng.integers(0, len(convex), 2000)
    only = np.zeros_like(x, dtype=bool)
    only[np.arange(2000), np.asarray(convex)[single]] = True
    step = np.where((step == 0).all(axis=1, keepdims=True), np.where(only, STD, 0.0), step)
    return x, x + step


@pytest.mark.parametrize("arch", ["ficnn", "picnn"])
def test_mpc_predictions_are_non_decreasing_in_convex_inputs(
    arch: str, trained_mpc_networks: dict[str, ICNN]
) -> None:
    rng = np.random.default_rng(31)
    for net in (numpy_net(arch, "mpc", 5), trained_mpc_networks[arch]):
        x, x_up = monotone_pairs(arch, rng)
        assert np.all(net.predict(x_up) >= net.predict(x) - 1e-12)


def test_amos_predictions_can_decrease_in_a_convex_input() -> None:
    rng = np.random.default_rng(32)
    x, x_up = monotone_pairs("picnn", rng)
    net = numpy_net("picnn", "amos", 5)
    assert np.any(net.predict(x_up) < net.predict(x) - 1e-6)
