"""One site for a test of a running ``serve``: a simulated clock, a store with a day of history,
a recorder of the rooms' valve commands and a :class:`ContractGateway` per room on a broker, the
controller's configuration, and the ``serve`` processes the test starts.

:func:`live_site` makes it for a ``with`` block; at the block's end every ``serve`` still running
is stopped by its process id, then the gateways and the recorder.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from contract_gateway import ContractGateway
from local_broker import BrokerAddress
from models.timebase import parse_utc
from service_harness import Recorder, Serve, TimeBase, free_port, seed_history, write_config


@dataclass
class LiveSite:
    """The site of :func:`live_site`; ``bases`` maps each room to its base topic."""

    broker: BrokerAddress
    clock: TimeBase
    store: Path
    tmp: Path
    name: str
    bases: dict[str, str]
    models: list[Path]
    recorder: Recorder
    gateways: dict[str, ContractGateway]
    api_port: int
    serves: list[Serve] = field(default_factory=list)

    @property
    def gateway(self) -> ContractGateway:
        """The gateway of the site's one room."""
        (only,) = self.gateways.values()
        return only

    def config(self, file: str = "controller", *, room: dict[str, Any] | None = None,
               sections: dict[str, dict[str, Any]] | None = None) -> Path:
        """The controller's configuration ``tmp/<file>.toml``: every room on its base with the
        site's models, at most 0.25 kWh of heat a period, a sensor interval of 60 s; ``room``
        adds or replaces keys of every room, ``sections`` adds keys to ``mqtt``, ``api`` or
        ``store``."""
        rooms = [{"name": name, "base": base, "models": [str(p) for p in self.models],
                  "max_heat_kwh": 0.25, "sensor_interval_s": 60, **(room or {})}
                 for name, base in self.bases.items()]
        return write_config(self.tmp / f"{file}.toml", broker_port=self.broker.port,
                            api_port=self.api_port, store=self.store, site=self.name,
                            sections=sections, rooms=rooms)

    def mpc_commands_after(self, sim_s: float) -> list[dict[str, object]]:
        """The MPC's commands recorded so far that are stamped after ``sim_s``."""
        return [c for c in self.recorder.commands()
                if c["mode"] == "mpc" and parse_utc(str(c["ts"])) > sim_s]

    def serve(self, config: Path, log: str = "serve", **options: Any) -> Serve:
        """``serve --config config`` on the site's clock and API port, its output in
        ``tmp/<log>.log`` (``options``: those of :class:`Serve`); not waited for."""
        started = Serve(config, self.clock, self.api_port, self.tmp / f"{log}.log", **options)
        self.serves.append(started)
        return started


@contextmanager
def live_site(broker: BrokerAddress, tmp: Path, *, name: str, start: str, speed: float,
              models: list[Path], bases: dict[str, str], history: bool = True,
              room_c: float = 24.5, gateways: bool = True, also_record: Sequence[str] = (),
              persistent: bool = False) -> Iterator[LiveSite]:
    """A :class:`LiveSite` named ``name`` whose clock starts at ``start`` (ISO 8601) and runs at
    ``speed`` simulated seconds per second, its store ``tmp/store.sqlite``.

    ``history``: 25 h of grid rows before the start for every room (the room at ``room_c``, the
    gateway's weather), so that the MPC decides from the first cycle; ``gateways``: a
    :class:`ContractGateway` per room, started; the recorder keeps every room's valve commands
    and ``also_record`` (with ``persistent``, a session that outlives a broker's restart).
    """
    clock = TimeBase.now(start, speed)
    store = tmp / "store.sqlite"
    if history:
        for room in bases:
            seed_history(store, room, clock.start_s, room_c=room_c,
                         ambient_c=ContractGateway.ambient_c,
                         solar_w_m2=ContractGateway.solar_w_m2)
    recorder = Recorder(broker.host, broker.port,
                        [*(f"{base}/valve/command" for base in bases.values()), *also_record],
                        persistent=persistent)
    started: dict[str, ContractGateway] = {}
    site = LiveSite(broker, clock, store, tmp, name, bases, models, recorder, started,
                    free_port())
    try:
        if gateways:
            for room, base in bases.items():
                started[room] = ContractGateway(broker.host, broker.port, base, clock.start_s,
                                                speed, clock.anchor_wall_s).start()
        yield site
    finally:
        for serve in site.serves:
            serve.stop()
        for gateway in started.values():
            gateway.stop()
        recorder.close()
