"""The broker stopped for five simulated minutes in the middle of a run, then started again on the
same port: the controller reconnects and resubscribes, at most one cycle falls back, and no
command is lost or sent twice.

The outage is five minutes of the run's simulated time, 2.5 s of wall time at 120x: it spans
one cycle instant (the broker stops two simulated minutes before it and returns three after), as
a five-minute outage at real speed spans at most one. The reconnection backoff is in wall time
(1 to 2 s here), so the controller is back within a few simulated minutes of the broker.

The commands are checked on the broker's side by a subscriber with a persistent session, which
mosquitto (with persistence) keeps across its restart: every command the controller handed to
its MQTT client, including those queued while the broker was away, must arrive, each sequence
number once (a QoS 1 redelivery would be the identical message), and every cycle in the store's
decisions table must be among them.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import pytest

from live_site import live_site
from local_broker import Mosquitto
from models.timebase import parse_utc
from service.store import Store
from service_harness import wait_for

pytestmark = pytest.mark.slow  # a real serve or many generated files: 10-60 s

SPEED = 120.0
BASE = "icnn-mpc/outage/r"
PERIOD_S = 1200


def test_a_broker_outage_loses_and_doubles_nothing(model_pair: list[Path], tmp_path: Path) -> None:
    with Mosquitto(tmp_path) as broker, live_site(
            broker, tmp_path, name="outage", start="2021-07-05T10:08:00Z", speed=SPEED,
            models=model_pair, bases={"r": BASE}, persistent=True) as site:
        clock, recorder, store = site.clock, site.recorder, site.store
        serve = site.serve(site.config(
            sections={"mqtt": {"reconnect_min_s": 1.0, "reconnect_max_s": 2.0}}))
        serve.wait_healthy()
        wait_for(lambda: any(c["mode"] == "mpc" for c in recorder.commands()), 40,
                 "the first MPC command")
        first_mpc = min(parse_utc(c["ts"]) for c in recorder.commands() if c["mode"] == "mpc")
        t_outage = (int(clock.now_s() + 240) // PERIOD_S + 1) * PERIOD_S
        wait_for(lambda: clock.now_s() >= t_outage - 120, 30, "two minutes before a cycle")
        broker.stop()
        stopped_at = clock.now_s()
        wait_for(lambda: clock.now_s() >= t_outage + 180, 10, "five minutes later")
        broker.start()
        restarted_at = clock.now_s()
        wait_for(lambda: len([c for c in recorder.commands() if c["mode"] == "mpc"
                              and parse_utc(c["ts"]) > t_outage + PERIOD_S]) >= 1,
                 2.5 * PERIOD_S / SPEED + 5, "an MPC cycle after the outage")
        metrics = serve.metrics()
        published = sum(v for k, v in metrics.items()
                        if k.startswith("icnn_mpc_commands_published_total"))
        wait_for(lambda: len({c["seq"] for c in recorder.commands()}) >= published, 10,
                 "every published command at the subscriber")
    code = serve.stop()  # stopped at the site's end: its exit status
    assert code == 0, serve.output()[-2000:]
    log = serve.output()
    print(f"outage {stopped_at - t_outage:+.0f} s .. {restarted_at - t_outage:+.0f} s around the "
          f"cycle at {t_outage:.0f}; reconnects {metrics['icnn_mpc_broker_reconnects_total']:.0f}"
          f"; {published:.0f} commands published")
    assert metrics["icnn_mpc_broker_reconnects_total"] >= 1
    assert "(connection 2), 3 subscriptions" in log  # resubscribed

    # nothing twice: one payload per sequence number
    payloads: dict[int, set[str]] = defaultdict(set)
    for c in recorder.commands():
        payloads[int(c["seq"])].add(json.dumps(c, sort_keys=True))
    assert all(len(p) == 1 for p in payloads.values())
    # nothing lost: the sequence numbers are contiguous, as many as the controller published,
    # and every recorded cycle's command is among them
    seqs = sorted(payloads)
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))) and len(seqs) >= published
    first_cycle = int(first_mpc) // PERIOD_S * PERIOD_S  # the command's ts is its publication
    decisions = Store(store).decisions("r", first_cycle, 2**40)
    assert decisions[0].mode == "mpc" and {d.seq for d in decisions} <= set(seqs)
    # the cycle in the outage may fall back; those around it are the MPC's
    around = [d for d in decisions if t_outage - PERIOD_S <= d.time_s <= t_outage + PERIOD_S]
    assert [d.time_s for d in around] == [t_outage - PERIOD_S, t_outage, t_outage + PERIOD_S]
    print("cycles around the outage:", [(d.time_s - t_outage, d.mode, d.reason) for d in around])
    assert sum(d.mode != "mpc" for d in around) <= 1, [(d.mode, d.reason) for d in around]
    assert around[0].mode == "mpc" and around[2].mode == "mpc"
    # no command is stamped before an earlier one
    stamps = [parse_utc(c["ts"]) for c in sorted(recorder.commands(), key=lambda c: c["seq"])]
    assert stamps == sorted(stamps)
