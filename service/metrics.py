"""The controller's Prometheus metrics, in a registry of their own (one per service instance).

Reasons are bounded label values (a fallback's :class:`models.control.decision.DecisionKind`, a
rejection's reason), never free text, so the number of series stays small.
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest


class Metrics:
    """Counters, gauges and the solve-time histogram of one service."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.cycles = Counter("icnn_mpc_cycles", "Control cycles run", ["room"], registry=r)
        self.fallbacks = Counter("icnn_mpc_fallbacks", "Cycles decided by the thermostat",
                                 ["room", "reason"], registry=r)
        self.floors = Counter("icnn_mpc_safety_floor", "Cycles whose MPC duty the safety floor "
                              "raised to the thermostat's or closed", ["room"], registry=r)
        self.rejected = Counter("icnn_mpc_rejected_payloads",
                                "MQTT payloads rejected, by topic kind and reason",
                                ["kind", "reason"], registry=r)
        self.accepted = Counter("icnn_mpc_accepted_payloads", "MQTT payloads accepted",
                                ["kind"], registry=r)
        self.commands = Counter("icnn_mpc_commands_published", "Valve commands published",
                                ["room", "mode"], registry=r)
        self.publish_failures = Counter("icnn_mpc_publish_failures",
                                        "Valve commands the MQTT client could not queue",
                                        ["room"], registry=r)
        self.reconnects = Counter("icnn_mpc_broker_reconnects", "Connections to the broker after "
                                  "the first", registry=r)
        self.connected = Gauge("icnn_mpc_broker_connected", "1 while connected to the broker",
                               registry=r)
        self.store_errors = Counter("icnn_mpc_store_errors", "Store operations that failed",
                                    ["operation"], registry=r)
        self.store_pending = Gauge("icnn_mpc_store_pending_cycles", "Cycles kept in memory "
                                   "while the store refuses writes", registry=r)
        self.store_rejected = Gauge("icnn_mpc_store_rejected_cycles", "Cycles the store could "
                                    "not record for their content and dropped, since start",
                                    registry=r)
        self.auth_failures = Counter("icnn_mpc_auth_failures", "Requests refused for a missing "
                                     "or wrong token", registry=r)
        self.solve_seconds = Histogram(
            "icnn_mpc_solve_seconds", "Wall time of the MPC decision (build and solve)",
            buckets=(0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 30.0),
            registry=r)
        self.cycle_seconds = Histogram(
            "icnn_mpc_cycle_seconds", "Wall time from wake-up to the command handed to MQTT",
            buckets=(0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0, 2.0, 5.0, 10.0, 30.0),
            registry=r)
        self.site_cycle_seconds = Histogram(
            "icnn_mpc_site_cycle_seconds", "Wall time of one control cycle of every room, from "
            "wake-up to the last room's command handed to MQTT (must stay well inside a period)",
            buckets=(0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0),
            registry=r)
        self.duty = Gauge("icnn_mpc_duty", "Last published duty cycle", ["room"], registry=r)
        self.phase = Gauge("icnn_mpc_lifecycle_phase", "1 for a commissioned room's phase "
                           "(commissioning, shadow, mpc), 0 for the others", ["room", "phase"],
                           registry=r)
        self.pulse_swing = Gauge("icnn_mpc_pulse_swing_kelvin", "How much the valve's pulses "
                                 "swing a room of hand-placed models, K (NaN until measured)",
                                 ["room"], registry=r)
        self.training_jobs = Counter("icnn_mpc_training_jobs", "Training jobs finished, by "
                                     "outcome (accepted: a candidate shadows)",
                                     ["room", "outcome"], registry=r)

    def render(self) -> bytes:
        return generate_latest(self.registry)
