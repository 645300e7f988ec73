"""Clocks for pacing the control loop (seconds).

:class:`RealClock` is ``time.monotonic``/``time.sleep``. :class:`SimulatedClock`
advances only when slept on or told to, so tests and ``--emulate`` runs go
faster than real time with the same pacing code.
"""

from __future__ import annotations

import threading
import time


class RealClock:
    """Wall-clock time (``time.monotonic``, s)."""

    simulated = False

    def now(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)

    def sleep_until(self, t: float) -> None:
        self.sleep(t - self.now())


class SimulatedClock:
    """A clock that jumps: :meth:`sleep` advances it instantly. Thread-safe."""

    simulated = True

    def __init__(self, start: float = 0.0) -> None:
        self._t = float(start)
        self._lock = threading.Lock()

    def now(self) -> float:
        with self._lock:
            return self._t

    def advance(self, seconds: float) -> None:
        if seconds > 0:
            with self._lock:
                self._t += seconds

    def sleep(self, seconds: float) -> None:
        self.advance(seconds)

    def sleep_until(self, t: float) -> None:
        with self._lock:
            if t > self._t:
                self._t = t
