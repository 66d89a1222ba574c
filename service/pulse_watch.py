"""The pulse watch of a room that runs hand-placed models: how much its valve's pulses swing it.

A commissioned room chooses its pulse period from its own excitation (service.commissioning);
a room whose models were placed by hand keeps ``pwm_period_s``, because its models learned the
period of the data they were trained on. It still measures what that period does: every
control period one MPC command held throughout is a swing sample, and the thermostat's and the
MPC's periods with the valve shut or open throughout are the baseline
(models.control.pulse). The report, judged against the room's ``pulse_swing_k``, is in
``/status`` and on the dashboard, and says when a shorter period would suit the room. The
samples are kept in the store's state table, so a restart goes on from them.
"""

from __future__ import annotations

import logging
from collections import deque

from models.control.pulse import (
    SwingReport,
    SwingSample,
    samples_from_doc,
    samples_to_doc,
    swing_report,
)
from service.store import Store, StoreError

log = logging.getLogger(__name__)

#: the state table's key of the samples
WATCH_KEY = "pulse_watch"
#: the samples kept, the newest (a week of control periods)
MAX_SAMPLES = 504


class PulseWatch:
    """The swing samples of one room at its ``period_s`` (and steady ones), with the report.

    tolerance_k : the most a pulse should swing the room, K; min_samples : pulsing and steady
    samples needed before a swing is reported."""

    def __init__(self, store: Store, room: str, period_s: int, tolerance_k: float,
                 min_samples: int) -> None:
        self.store, self.room = store, room
        self.period_s, self.tolerance_k, self.min_samples = period_s, tolerance_k, min_samples
        self.samples: deque[SwingSample] = deque(maxlen=MAX_SAMPLES)
        self._within: bool | None = None

    def restore(self) -> None:
        """The samples of the store (none where it cannot be read)."""
        try:
            doc = self.store.state_doc(self.room, WATCH_KEY)
        except StoreError as exc:
            log.error("room %s: reading the pulse watch failed: %s", self.room, exc)
            return
        try:
            self.samples.extend(samples_from_doc((doc or {}).get("samples", [])))
        except (TypeError, ValueError) as exc:
            log.error("room %s: the stored pulse watch is unreadable (%s); starting afresh",
                      self.room, exc)
            self.samples.clear()
        self._within = self.report().within

    def record(self, sample: SwingSample, now_s: float) -> None:
        """Keep a sample of the room's period or a steady one (others are not this room's
        pulses), store the samples, and log when the verdict changes."""
        if sample.period_s != self.period_s and not sample.steady():
            return
        self.samples.append(sample)
        doc = {"samples": samples_to_doc(self.samples)}
        try:
            self.store.set_state_doc(self.room, WATCH_KEY, doc, now_s, None)
        except StoreError as exc:
            log.error("room %s: storing the pulse watch failed: %s", self.room, exc)
        report = self.report()
        if report.within is not None and report.within != self._within:
            (log.info if report.within else log.warning)("room %s: %s", self.room,
                                                         report.text())
        self._within = report.within

    def report(self) -> SwingReport:
        return swing_report(list(self.samples), self.period_s, self.tolerance_k,
                            self.min_samples)
