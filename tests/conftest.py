"""Shared fixtures (a real mosquitto broker on a free local port, a trained model pair) and the
rule that sorts the suite into two tiers.

A test is ``slow`` when it starts a real process (broker, serve, sim-room, chromium, docker, a
Python child), trains a model, or takes more than about a second of CPU on a two-core machine.
At collection this file marks every test that uses a fixture of ``SLOW_FIXTURES`` (directly or
through another fixture), carries a marker of ``SLOW_MARKERS``, or is named in ``SLOW_TESTS``;
the rest of the slow tests carry ``@pytest.mark.slow`` in their own module. ``make check`` runs
the fast tier (``-m "not slow"``), ``make test`` and CI everything.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

#: Fixtures that start a real process or train a model. A bare name is a fixture of this file;
#: "test_x.py::name" is a module's own fixture of that name (names like ``site`` or ``models``
#: mean other things elsewhere).
SLOW_FIXTURES = frozenset({
    "model_pair",  # trains a 20- and a 180-minute PICNN
    "mosquitto_broker",  # a mosquitto process
    "test_backtest.py::models",  # trains a pair
    "test_broker_security.py::broker",  # a mosquitto with the site's ACL and TLS
    "test_container.py::engine",  # docker
    "test_dashboard.py::demo_models",  # trains the demo's pair in child processes
    "test_demo.py::demo_out",  # the same
    "test_experiment_horizon.py::season",  # trains the experiment's networks
    "test_icnn.py::trained_mpc_networks",  # fits two PICNNs
    "test_simroom.py::site_broker",  # a mosquitto with the site's ACL and TLS
})

#: Markers that mean a real process.
SLOW_MARKERS = frozenset({"broker"})

#: Slow tests of modules that do not mark them themselves: "test_x.py::function" is every case
#: of the function, "test_x.py::function[id]" one case. tests/test_tiers.py checks that each
#: still names a test function.
SLOW_TESTS = frozenset({
    # closed-loop days of the room
    "test_backtest.py::test_the_oracle_plans_with_the_mpcs_margin",
    "test_backtest.py::test_backtest_command_writes_kpi_and_figure",
    "test_decision.py::test_the_safety_floor_holds_whatever_the_model_planned[cooling]",
    "test_room.py::test_free_floating_payerne_june_stays_plausible",
    "test_simdata.py::test_disturbances_change_the_data",
    # Python children that import the packages
    "test_layout.py::test_prediction_and_optimisation_do_not_import_torch",
    "test_layout.py::test_models_never_import_the_service_layer",
    "test_layout.py::test_the_live_room_device_does_not_import_the_data_generator",
    "test_layout.py::test_the_import_graph_has_no_cycles",
    "test_public_api.py::test_the_prediction_names_do_not_bring_torch",
    "test_store.py::test_committed_cycles_survive_kill_9",
    # long horizons, brute force and random plans against the solvers
    "test_leak.py::test_exact_jacobian_is_non_negative[leak-72]",
    "test_leak.py::test_exact_jacobian_is_non_negative[stable-72]",
    "test_leak.py::test_exact_jacobian_is_non_negative[mass-72]",
    "test_leak.py::test_linearisation_has_spectral_radius_below_one_at_random_states[armax]",
    "test_leak.py::test_linearisation_has_spectral_radius_below_one_at_random_states[mass]",
    "test_oracle.py::test_no_random_plan_beats_the_oracle",
    "test_oracle.py::test_the_qp_optimum_is_the_brute_force_optimum",
    # training
    "test_multistep.py::test_the_stable_forms_learn_the_rc_room_over_six_hours[picnn-mass]",
    "test_multistep.py::test_the_stable_forms_learn_the_rc_room_over_six_hours[picnn-stable]",
    "test_training.py::test_amos_network_learns_a_linear_rc_room",
    "test_training.py::test_cross_validate_shapes_its_result",
    "test_training.py::test_cv_command_writes_json_and_plot",
    "test_training.py::test_mpc_network_learns_a_linear_system_of_its_class",
})


#: ``make test`` runs on two workers (pytest-xdist, ``--dist loadgroup``). The slow tests that
#: run real processes on an accelerated clock (a live site, a broker outage, a browser) judge
#: timing, so they form one xdist group and run one at a time on one worker: those of
#: ``LIVE_MODULES``, those that use a fixture of ``LIVE_FIXTURES`` or carry a marker of
#: ``SLOW_MARKERS`` (a real broker), and those of ``LIVE_TESTS``. The container test is a group
#: of its own (``CONTAINER_MODULE``): its image builds take minutes on a cold engine and run
#: beside the live group instead of after it.
LIVE_MODULES = frozenset({
    "test_api_hardening.py",
    "test_api_schema.py",
    "test_dashboard.py",
    "test_demo.py",
    "test_fault_broker.py",
    "test_fault_solver.py",
    "test_fault_store.py",
    "test_fuzz_mqtt.py",
    "test_serve_closed_loop.py",
    "test_serve_gateway.py",
    "test_startup_errors.py",
})
LIVE_FIXTURES = frozenset({
    "mosquitto_broker",
    "test_broker_security.py::broker",
    "test_simroom.py::site_broker",
})
LIVE_TESTS = frozenset({
    "test_scheduler.py::test_clock_jumps_neither_double_nor_skip_a_cycle",
    "test_store.py::test_committed_cycles_survive_kill_9",
})
CONTAINER_MODULE = "test_container.py"


def _uses(item: pytest.Item, fixtures: frozenset[str]) -> bool:
    module = item.path.name
    names = getattr(item, "fixturenames", ())
    return any(name in fixtures or f"{module}::{name}" in fixtures for name in names)


def xdist_group(item: pytest.Item) -> str | None:
    """The xdist group of a slow ``item``: ``live``, ``container`` or None (any worker)."""
    if item.get_closest_marker("slow") is None:
        return None
    module = item.path.name
    if module == CONTAINER_MODULE:
        return "container"
    function = getattr(item, "originalname", item.name)
    if (module in LIVE_MODULES or _uses(item, LIVE_FIXTURES)
            or any(item.get_closest_marker(name) is not None for name in SLOW_MARKERS)
            or f"{module}::{function}" in LIVE_TESTS):
        return "live"
    return None


def is_slow_by_rule(item: pytest.Item) -> bool:
    """Whether ``item`` uses a fixture of ``SLOW_FIXTURES`` (in its closure), carries a marker
    of ``SLOW_MARKERS`` or is named in ``SLOW_TESTS``."""
    module = item.path.name
    function = getattr(item, "originalname", item.name)
    if {f"{module}::{item.name}", f"{module}::{function}"} & SLOW_TESTS:
        return True
    if any(item.get_closest_marker(name) is not None for name in SLOW_MARKERS):
        return True
    return _uses(item, SLOW_FIXTURES)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark ``slow`` every test that :func:`is_slow_by_rule` finds, and put each slow one in
    its xdist group (:func:`xdist_group`)."""
    for item in items:
        if item.get_closest_marker("slow") is None and is_slow_by_rule(item):
            item.add_marker(pytest.mark.slow)
        group = xdist_group(item)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))


@dataclass(frozen=True)
class Broker:
    host: str
    port: int


@pytest.fixture(scope="session")
def model_pair(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """A 20-minute and a 180-minute picnn-mpc trained once for the whole session: every test
    that needs a trained pair shares it (and is slow)."""
    from service_harness import train_model_pair

    return train_model_pair(tmp_path_factory.mktemp("models"))


@pytest.fixture(scope="session")
def mosquitto_broker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Broker]:
    """A mosquitto on 127.0.0.1 for the whole session (anonymous, no persistence).

    Tests share it, so each should use its own base topic.
    """
    from local_broker import HOST, mosquitto_binary, running_mosquitto
    from service_harness import free_port

    mosquitto_binary()  # skips without it
    port = free_port()
    config = tmp_path_factory.mktemp("mosquitto") / "mosquitto.conf"
    config.write_text(
        f"listener {port} {HOST}\nallow_anonymous true\npersistence false\n"
        "log_dest stderr\nlog_type error\nlog_type warning\n",
        encoding="utf-8",
    )
    with running_mosquitto(config, [port]):
        yield Broker(HOST, port)
