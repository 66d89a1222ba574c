"""The live controller against a gateway written from the MQTT contract alone (not the project's
simulated room): MPC commands executed as PWM, the override round trip over HTTP, a stale sensor,
and a ``kill -9`` with restart. The steps share one running site and run in file order."""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from conftest import Broker
from contract_gateway import ContractGateway
from live_site import LiveSite, live_site
from models.timebase import parse_utc
from service.scheduler import EARLY_FRACTION
from service_harness import Recorder, Serve, TimeBase, wait_for

SPEED = 600.0
BASE = "icnn-mpc/gw/bedroom"
PERIOD_WALL_S = 1200.0 / SPEED


@dataclass
class Site:
    """The live site, its controller's configuration and the ``serve`` now running."""

    live: LiveSite
    config: Path
    serve: Serve

    @property
    def clock(self) -> TimeBase:
        return self.live.clock

    @property
    def gateway(self) -> ContractGateway:
        return self.live.gateway

    @property
    def recorder(self) -> Recorder:
        return self.live.recorder

    def restart(self) -> None:
        self.serve = self.live.serve(self.config, "serve-2")
        self.serve.wait_healthy()

    def commands_after(self, sim_s: float) -> list[dict[str, object]]:
        return [c for c in self.recorder.commands() if parse_utc(str(c["ts"])) >= sim_s]


@pytest.fixture(scope="module")
def site(mosquitto_broker: Broker, model_pair: list[Path],
         tmp_path_factory: pytest.TempPathFactory) -> Iterator[Site]:
    tmp = tmp_path_factory.mktemp("gateway-site")
    # no history: the controller warms up on the gateway's readings
    with live_site(mosquitto_broker, tmp, name="gw", start="2021-07-05T00:00:00Z", speed=SPEED,
                   models=model_pair, bases={"bedroom": BASE}, history=False,
                   also_record=[f"{BASE}/controller/status",
                                "icnn-mpc/gw/controller/availability"]) as live:
        config = live.config(room={"sensor_interval_s": 150})
        s = Site(live, config, live.serve(config, "serve-1"))
        s.serve.wait_healthy()
        yield s


def _mpc_in_charge(site: Site) -> bool:
    """The MPC decides the room: its plan, or its safety floor (which hands the room to the
    thermostat between cycles while the room is out of the band)."""
    return str(site.serve.status("bedroom")["kind"]) in ("mpc", "floor")


def test_a_gateway_of_the_contract_alone_gets_mpc_commands(site: Site) -> None:
    # 8 h of history first (the 180-minute model's features), then the MPC decides
    wait_for(lambda: _mpc_in_charge(site), 9.5 * 3600 / SPEED + 10, "the MPC to take over")
    start = site.clock.now_s()
    wait_for(lambda: len([c for c in site.commands_after(start) if c["mode"] == "mpc"]) >= 3,
             4 * PERIOD_WALL_S + 5, "three MPC cycles")
    mpc = [c for c in site.commands_after(start) if c["mode"] == "mpc"]
    assert all(c["period_s"] == 1200 for c in mpc)
    assert all(0.0 <= float(str(c["duty"])) <= 1.0 for c in mpc)
    # one command per grid instant, in order: a command is stamped when its cycle woke (at
    # most EARLY_FRACTION of a period early, later by the scheduler's lateness), so the instant
    # it served is its stamp rounded as the scheduler rounds; at 1200x a slow search (over a
    # second of wall time) coalesces the next instant into the one after
    stamps = [parse_utc(str(c["ts"])) for c in mpc]
    instants = [math.floor(t / 1200 + EARLY_FRACTION) * 1200 for t in stamps]
    assert all(b > a for a, b in itertools.pairwise(instants)), (stamps, instants)
    log = site.gateway.log
    assert log.minutes_commanded > 0 and site.gateway.log.local_since is None
    seqs = [int(c["seq"]) for c in site.recorder.commands()]  # type: ignore[call-overload]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


def test_override_round_trip_over_http(site: Site) -> None:
    http = site.serve.http
    assert http.put("/rooms/bedroom/override", json={"reason": "x"}).status_code == 401
    assert http.put("/rooms/bedroom/override", json={"reason": "x"},
                    headers={"Authorization": "Bearer wrong-token-0123456789"}).status_code == 401
    assert _mpc_in_charge(site)
    put_at = site.clock.now_s()
    response = http.put("/rooms/bedroom/override", headers=site.serve.auth(),
                        json={"reason": "window cleaning"})
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["override"]["reason"] == "window cleaning"
    assert body["override"]["actor"] == "127.0.0.1"
    assert body["audit"][0]["event"] == "override set"
    wait_for(lambda: any(c["mode"] == "thermostat" for c in site.commands_after(put_at)),
             5.0, "a thermostat command")
    first = next(c for c in site.commands_after(put_at) if c["mode"] == "thermostat")
    assert parse_utc(str(first["ts"])) - put_at <= 60.0
    assert first["period_s"] == 60
    # while it lasts only thermostat commands go out
    time.sleep(1.5 * PERIOD_WALL_S)
    assert all(c["mode"] == "thermostat" for c in site.commands_after(put_at))
    deleted_at = site.clock.now_s()
    response = http.delete("/rooms/bedroom/override", headers=site.serve.auth())
    assert response.status_code == 200 and response.json()["override"] is None
    wait_for(lambda: any(c["mode"] == "mpc" for c in site.commands_after(deleted_at)),
             PERIOD_WALL_S + 3.0, "the MPC at the next cycle")
    back = next(c for c in site.commands_after(deleted_at) if c["mode"] == "mpc")
    assert parse_utc(str(back["ts"])) - deleted_at <= 1200 + 60


def test_a_stale_room_sensor_hands_over_and_back(site: Site) -> None:
    max_age_s = 300.0
    wait_for(lambda: _mpc_in_charge(site), 2 * PERIOD_WALL_S + 3, "MPC mode")
    site.gateway.publish_room_temperature = False
    stopped_at = site.clock.now_s()
    wait_for(lambda: site.serve.status("bedroom")["kind"] == "signals", 5.0, "the fallback")
    status = site.serve.status("bedroom")
    assert status["reason"].startswith("signals: room_temperature")
    first = next(c for c in site.commands_after(stopped_at) if c["mode"] == "thermostat")
    # within the maximum age, plus the last reading's age and the minute job's step
    assert parse_utc(str(first["ts"])) - stopped_at <= max_age_s + 60 + 60
    assert not status["signals"]["room_temperature"]["fresh"]
    site.gateway.publish_room_temperature = True
    back_at = site.clock.now_s()
    wait_for(lambda: any(c["mode"] == "mpc" for c in site.commands_after(back_at)),
             PERIOD_WALL_S + 5, "the MPC again")
    back = next(c for c in site.commands_after(back_at) if c["mode"] == "mpc")
    assert parse_utc(str(back["ts"])) - back_at <= 1200 + 120


def test_kill_9_goes_offline_expires_and_resumes(site: Site) -> None:
    serve = site.serve
    r = serve.http.put("/rooms/bedroom/override", headers=serve.auth(),
                       json={"reason": "kept across a restart"})
    assert r.status_code == 200
    wait_for(lambda: serve.status("bedroom")["last_command"]["mode"] == "thermostat", 5, "cmd")
    last_seq = max(int(c["seq"]) for c in site.recorder.commands())  # type: ignore[call-overload]
    stored_hours = len(serve.http.get("/history", params={"room": "bedroom"}).json()["readings"])
    serve.kill9()
    killed_at = site.clock.now_s()
    # the last will marks the site offline
    wait_for(lambda: any(p == b"offline" for p, _ in site.recorder.on("/availability")), 10,
             "the last will")
    # the retained command expires and the gateway's own thermostat takes over
    wait_for(lambda: site.gateway.log.local_since is not None, 10.0, "the local thermostat")
    assert site.gateway.log.local_since - killed_at <= 2 * 60 + 120  # type: ignore[operator]
    site.restart()
    status = site.serve.status("bedroom")
    assert status["override"]["reason"] == "kept across a restart"
    assert status["mode"] == "thermostat"
    restarted_at = site.clock.now_s()
    wait_for(lambda: bool(site.commands_after(restarted_at)), 5.0, "a command after restart")
    assert min(int(c["seq"]) for c in site.commands_after(restarted_at)) > last_seq  # type: ignore[call-overload]
    lifted_at = site.clock.now_s()
    assert site.serve.http.delete("/rooms/bedroom/override",
                                  headers=site.serve.auth()).status_code == 200
    # the stored history covers the features: no cycle after the restart warms up, and the
    # first cycle after the override is lifted is the MPC's (a cycle between the restart and
    # the lifting, on a restart just before a grid instant, is still the override's)
    wait_for(lambda: any(c["mode"] == "mpc" for c in site.commands_after(restarted_at)),
             PERIOD_WALL_S + 5, "the first cycle")
    history = site.serve.http.get("/history", params={"room": "bedroom"}).json()
    after = [d for d in history["decisions"] if parse_utc(d["ts"]) > restarted_at]
    assert not [d for d in after if d["reason"].startswith("warming up")], after
    lifted = [d for d in after if parse_utc(d["ts"]) > lifted_at]
    assert lifted and lifted[0]["mode"] == "mpc", after[:3]
    assert stored_hours > 0
    assert site.recorder.on("/availability")[-1][0] == b"online"
