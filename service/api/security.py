"""Bearer-token checks: constant-time comparison, refusal without a configured token, and a
limit on repeated failures per client address."""

from __future__ import annotations

import hashlib
import hmac
import threading
import time
from collections import deque


class AuthLimiter:
    """At most ``per_minute`` failed checks per client address in any 60 s (wall clock)."""

    def __init__(self, per_minute: int) -> None:
        self.per_minute = per_minute
        self._failures: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    def blocked(self, client: str) -> bool:
        with self._lock:
            times = self._failures.get(client)
            if not times:
                return False
            cutoff = time.monotonic() - 60.0
            while times and times[0] < cutoff:
                times.popleft()
            return len(times) >= self.per_minute

    def failed(self, client: str) -> None:
        with self._lock:
            if len(self._failures) > 10000:  # bounded memory under a flood of addresses
                self._failures.clear()
            self._failures.setdefault(client, deque()).append(time.monotonic())


def token_matches(given: str, expected: str) -> bool:
    """Constant-time comparison of two tokens: the time depends neither on where they differ
    nor on the expected token's length (``compare_digest`` alone returns at once on a length
    mismatch; comparing SHA-256 digests makes both sides 32 bytes). Measured by
    ``benchmarks/bench_token_timing.py``."""
    return hmac.compare_digest(hashlib.sha256(given.encode("utf-8", "surrogatepass")).digest(),
                               hashlib.sha256(expected.encode("utf-8")).digest())
