"""A commissioned room's lifecycle: ``commissioning`` -> ``shadow`` -> ``mpc``, and back.

- ``commissioning``: no model acts. The thermostat keeps the band and the valve follows the
  excitation wherever the room is inside it with a margin; once the room has ``min_days`` of
  data a training job fits candidates and the gate judges them.
- ``shadow``: an accepted candidate plans every cycle without acting, for ``shadow_hours``; the
  live model, if there is one, keeps acting (else the room is run as in commissioning). Then
  the candidate is scored on the shadow period as the gate scores: it becomes ``mpc``'s live
  model, or is dropped with the reason (back to ``commissioning`` where no model is live).
- ``mpc``: the live model acts. A training job runs every ``retrain_days`` on the grown data,
  through the same gate and shadow; a comfort watchdog that trips twice in 7 days sends the room
  back to ``shadow`` with the model live before (or to ``commissioning`` where there is none).

An operator promotes a version or rolls back to the previous live one at any time. Every
transition is a pure function of the state and returns the next state with the reason; the
controller stores it with an audit event (:meth:`service.store.Store.set_lifecycle`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

from models.timebase import format_utc

Phase = Literal["commissioning", "shadow", "mpc"]
PHASES: tuple[Phase, ...] = ("commissioning", "shadow", "mpc")
#: the comfort watchdog's trips counted against a live model, s
TRIP_WINDOW_S = 7 * 86400
#: trips within the window that take the model off
MAX_TRIPS = 2


@dataclass(frozen=True)
class Lifecycle:
    """One room's lifecycle state; times UTC epoch seconds, versions those of
    :mod:`service.registry`.

    live : the version acting in ``mpc`` (or while a candidate shadows); None: none
    candidate : the version in ``shadow``
    previous : the version live before ``live`` (what a rollback restores)
    training_due_s : the earliest time of the next training job (None: once data suffice)
    trips_s : the comfort watchdog's trips against ``live`` within the last 7 days
    shadow_cycles, shadow_failures : the candidate's cycles in shadow, and those without a
        usable plan
    """

    phase: Phase
    since_s: int
    reason: str
    live: str | None = None
    candidate: str | None = None
    previous: str | None = None
    training_due_s: int | None = None
    trips_s: tuple[int, ...] = field(default_factory=tuple)
    shadow_cycles: int = 0
    shadow_failures: int = 0

    def __post_init__(self) -> None:
        if self.phase not in PHASES:
            raise ValueError(f"lifecycle: unknown phase {self.phase!r}")
        if self.phase == "shadow" and self.candidate is None:
            raise ValueError("lifecycle: shadow without a candidate")
        if self.phase == "mpc" and self.live is None:
            raise ValueError("lifecycle: mpc without a live model")

    # -- storage -------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        doc = asdict(self)
        doc["trips_s"] = list(self.trips_s)
        return doc

    @classmethod
    def from_dict(cls, doc: dict[str, Any]) -> Lifecycle:
        """The state of a stored document; ValueError for one this version cannot read."""
        try:
            return cls(
                phase=doc["phase"], since_s=int(doc["since_s"]), reason=str(doc["reason"]),
                live=_version(doc.get("live")), candidate=_version(doc.get("candidate")),
                previous=_version(doc.get("previous")),
                training_due_s=None if doc.get("training_due_s") is None
                else int(doc["training_due_s"]),
                trips_s=tuple(int(t) for t in doc.get("trips_s", ())),
                shadow_cycles=int(doc.get("shadow_cycles", 0)),
                shadow_failures=int(doc.get("shadow_failures", 0)))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"lifecycle: unreadable document ({exc})") from None

    # -- transitions ---------------------------------------------------------------------------
    @classmethod
    def start(cls, now_s: int) -> Lifecycle:
        return cls("commissioning", now_s, "commissioning: no model yet; the thermostat keeps "
                   "the band and the excitation records the room's response")

    def accepted(self, version: str, now_s: int, reason: str) -> Lifecycle:
        """A candidate passed the gate: it shadows (the live model, if any, keeps acting)."""
        return replace(self, phase="shadow", since_s=now_s, candidate=version,
                       reason=f"shadow: {version} plans without acting ({reason})",
                       shadow_cycles=0, shadow_failures=0, training_due_s=None)

    def rejected(self, reason: str, now_s: int, retry_s: int) -> Lifecycle:
        """The training job's candidates were all rejected (or it failed): the phase stays,
        and the next job is due at ``retry_s``."""
        return replace(self, training_due_s=retry_s,
                       reason=f"{self.phase}: {reason}; next training {format_utc(retry_s)}")

    def shadowed(self, usable: bool) -> Lifecycle:
        """One more shadow cycle of the candidate (``usable``: its solve gave a plan)."""
        return replace(self, shadow_cycles=self.shadow_cycles + 1,
                       shadow_failures=self.shadow_failures + (0 if usable else 1))

    def promoted(self, now_s: int, reason: str, retrain_s: int) -> Lifecycle:
        """The candidate passed its shadow: it becomes the live model."""
        assert self.candidate is not None
        return Lifecycle("mpc", now_s, f"mpc: {self.candidate} live ({reason})",
                         live=self.candidate, previous=self.live, training_due_s=retrain_s)

    def dropped(self, now_s: int, reason: str, retry_s: int) -> Lifecycle:
        """The candidate failed its shadow: back to what acted before it."""
        phase: Phase = "mpc" if self.live is not None else "commissioning"
        return Lifecycle(phase, now_s, f"{phase}: {self.candidate} dropped after its shadow "
                         f"({reason})", live=self.live, previous=self.previous,
                         training_due_s=retry_s, trips_s=self.trips_s)

    def tripped(self, now_s: int) -> Lifecycle:
        """The comfort watchdog took the room from the live model; at the second trip within
        7 days the model is taken off: the version live before it shadows again, or the room
        commissions anew."""
        trips = (*[t for t in self.trips_s if t > now_s - TRIP_WINDOW_S], now_s)
        if self.phase != "mpc" or len(trips) < MAX_TRIPS:
            return replace(self, trips_s=trips)
        why = f"the comfort watchdog tripped {len(trips)} times in 7 days"
        if self.previous is not None:
            return Lifecycle("shadow", now_s, f"shadow: {self.live} taken off ({why}); "
                             f"{self.previous} shadows again", candidate=self.previous,
                             previous=self.live)
        return Lifecycle("commissioning", now_s, f"commissioning: {self.live} taken off "
                         f"({why})", previous=self.live)

    def operator_promoted(self, version: str, now_s: int, actor: str, retrain_s: int
                          ) -> Lifecycle:
        return Lifecycle("mpc", now_s, f"mpc: {version} promoted by {actor}", live=version,
                         previous=self.live if self.live != version else self.previous,
                         training_due_s=retrain_s)

    def rolled_back(self, now_s: int, actor: str, retrain_s: int) -> Lifecycle:
        """Back to the previous live version; ValueError where there is none."""
        if self.previous is None:
            raise ValueError("no previous model to roll back to")
        return Lifecycle("mpc", now_s, f"mpc: rolled back to {self.previous} by {actor}",
                         live=self.previous, previous=self.live, training_due_s=retrain_s)


def _version(value: Any) -> str | None:
    if value is None:
        return None
    if not isinstance(value, str):
        raise TypeError(f"a version must be a string, got {type(value).__name__}")
    return value
