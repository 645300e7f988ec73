"""Stopping real robots: the firmware has no watchdog, so the bridge does it.

:class:`Safety` owns the list of links and stops **every** robot (each link
tried on its own, so one dead link does not keep the others moving):

* on ``close()``, on any exception or ``KeyboardInterrupt`` (Ctrl-C) inside a step
  (:class:`~formation_env.hardware.env.RealFormationEnv` calls :meth:`Safety.stop_all`);
* on stale poses (older than ``pose_timeout``), a marker lost for more than
  ``max_missed_frames`` frames, a link error, a robot leaving the arena (its centre
  closer than ``arena_margin`` to the edge), low battery — :meth:`check_frame`
  and :meth:`check_battery` raise :class:`SafetyStop` after stopping;
* from the :class:`Watchdog` thread if ``step`` is not called within
  ``watchdog_timeout`` (s); the env then refuses to move until reset;
* when a robot stops answering: :meth:`Safety.check_alive`, every step, reads the
  battery of each robot whose last good reply is ``liveness_interval`` old and gives
  up ``link_silence`` (0.2 s) after that reply. Cost measured with three emulated
  robots over ptys at 20 Hz on a loaded 2-core machine: 7.6 ms mean, 13 ms p99 per
  step (each query waits 2 ms for trailing garbage), inside the pacing sleep.

:meth:`SafetyLimits.clip` bounds every command (speed limits always apply).

A stop is a write without acknowledgement. When it cannot be written (the port
has disappeared, the link was never opened) the robot keeps its last speed: the
bridge cannot stop it, so it says so — the ``stop`` record names it in
``failed`` with the error in ``errors``, and :attr:`Safety.unstopped` (and the
env's summary) keeps it until a later stop reaches it. Such a robot must be
stopped by hand. A stop that was written but lost on the way (a radio out of
range) cannot be seen by the link at all; only the camera (stale poses, the
arena check) can show that robot still moving.

Units: m, s, rad, mV.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from formation_env.hardware.link import BATTERY_PLAUSIBLE_MV, LinkError
from formation_env.validation import integer, number


class Terminated(BaseException):
    """A termination signal (SIGTERM, SIGHUP) arrived: raised in the main thread by the handler
    the bridge installs, so that every ``finally`` and the env's stop path run. A
    ``BaseException`` like ``KeyboardInterrupt``: ``except Exception`` does not swallow it."""

    def __init__(self, signum: int) -> None:
        import signal

        self.signum = int(signum)
        self.signame = signal.Signals(signum).name
        super().__init__(self.signame)


class SafetyStop(RuntimeError):
    """The robots were stopped for a safety reason (``reason``)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class SafetyLimits:
    """Limits of a real run (SI units, battery in mV).

    Attributes:
        v_max, omega_max: bounds on every commanded body velocity (m/s, rad/s).
        pose_timeout: poses older than this (s) stop the robots.
        max_missed_frames: consecutive frames a marker may be missing (its last pose held).
        arena: half-width of the square arena (m), None for none.
        arena_margin: stop when a robot's centre is closer than this to the edge (m).
        battery_min_mv: stop below this voltage (mV); 4 AAA NiMH cells: ≈ 4.2 V empty.
        battery_every: steps between battery checks (0: only at reset).
        watchdog_timeout: stop if ``step`` is not called for this long (s).
        link_silence: a robot whose last good reply is older than this (s of wall time) when
            the liveness query gives up is declared lost and every robot is stopped.
        liveness_interval: a robot is queried (battery read, 2 reply bytes) in a step when its
            last good reply is at least this old (s of wall time); at the default 20 Hz every
            robot is queried every step. A silent robot is so detected at most
            ``link_silence`` after its last good reply (plus the stop's write time).

    Every value is checked (finite, in range): ``ValueError`` names the field.
    """

    v_max: float = 0.3
    omega_max: float = 4.0
    pose_timeout: float = 0.3
    max_missed_frames: int = 3
    arena: float | None = None
    arena_margin: float = 0.05
    battery_min_mv: float = 4200.0
    battery_every: int = 100
    watchdog_timeout: float = 0.5
    link_silence: float = 0.2
    liveness_interval: float = 0.04

    def __post_init__(self) -> None:
        for name in ("v_max", "omega_max", "pose_timeout", "watchdog_timeout", "link_silence"):
            number(f"SafetyLimits.{name}", getattr(self, name), positive=True)
        number("SafetyLimits.liveness_interval", self.liveness_interval, minimum=0.0)
        number("SafetyLimits.arena_margin", self.arena_margin, minimum=0.0)
        for name in ("max_missed_frames", "battery_every"):
            value = getattr(self, name)
            integer(f"SafetyLimits.{name}", value, minimum=0)
        lo, hi = BATTERY_PLAUSIBLE_MV
        mv = number("SafetyLimits.battery_min_mv", self.battery_min_mv, minimum=0.0)
        if mv > hi:
            raise ValueError(f"SafetyLimits.battery_min_mv must be ≤ {hi} mV (4 AAA cells never read more), "
                             f"got {mv!r}")
        if self.arena is not None:
            arena = number("SafetyLimits.arena", self.arena, positive=True)
            if self.arena_margin >= arena:
                raise ValueError(f"SafetyLimits.arena_margin ({self.arena_margin!r} m) must be below the arena "
                                 f"half-width ({arena!r} m)")

    def clip(self, v: float, omega: float) -> tuple[float, float]:
        v = max(-self.v_max, min(self.v_max, v))
        omega = max(-self.omega_max, min(self.omega_max, omega))
        return v, omega


class Safety:
    """Stops every robot of a run (see the module docstring).

    Args:
        links: one :class:`~formation_env.hardware.link.Link` per robot (``None``: not ours to drive).
        names: robot names for messages.
        limits: :class:`SafetyLimits`.
        clock: the run's clock (s).
        log: a :class:`~formation_env.hardware.log.RunLog` for the stops (optional).
    """

    def __init__(self, links: Sequence[Any], names: Sequence[str], limits: SafetyLimits, clock: Any,
                 log: Any = None) -> None:
        self.links = list(links)
        self.names = list(names)
        self.limits = limits
        self.clock = clock
        self.log = log
        self.tripped: str | None = None  #: reason of the last safety stop, until reset
        self.stops = 0  #: stop_all calls
        self.unstopped: set[str] = set()  #: robots whose last stop could not be sent
        self._lock = threading.Lock()

    def stop_all(self, reason: str, *, confirm: bool = False) -> list[str]:
        """Send a stop to every robot with a link, each on its own; returns the names that failed
        (also kept in :attr:`unstopped` until a later stop reaches them). Never raises.

        ``confirm``: then ask each robot stopped for a reply to 0x81 (which stops it again),
        one attempt of its link's timeout each; the ``stop`` record lists in ``confirmed``
        those that answered (used on close: not from the watchdog or in a step)."""
        errors: dict[str, str] = {}
        confirmed: list[str] = []
        with self._lock:
            self.stops += 1
            for name, link in zip(self.names, self.links):
                if link is None:
                    continue
                try:
                    link.stop()
                except Exception as err:  # noqa: BLE001 - keep stopping the others whatever happens
                    errors[name] = f"{type(err).__name__}: {err}"
                    self.unstopped.add(name)
                else:
                    self.unstopped.discard(name)
            if confirm:
                for name, link in zip(self.names, self.links):
                    if link is not None and name not in errors:
                        try:
                            if link.confirm_stop():
                                confirmed.append(name)
                        except Exception:  # noqa: BLE001 - a confirmation must not break the stop
                            pass
        failed = list(errors)
        if self.log is not None:
            extra = {"confirmed": confirmed} if confirm else {}
            self.log.write("stop", self.clock.now(), reason=reason,
                           robots=[n for n, l in zip(self.names, self.links) if l is not None], failed=failed,
                           errors=errors, **extra)
        return failed

    def trip(self, reason: str) -> SafetyStop:
        """Stop everything, remember why, and return the exception to raise."""
        self.tripped = reason
        self.stop_all(reason)
        return SafetyStop(reason)

    def check_frame(self, now: float, frame_t: float, poses: Sequence[Any], missed: Sequence[int]) -> None:
        """Raise :class:`SafetyStop` (after stopping) on stale poses, a lost marker or leaving the arena."""
        lim = self.limits
        age = now - frame_t
        if not math.isfinite(age) or age > lim.pose_timeout:
            raise self.trip(f"stale poses: {age:.3f} s old (limit {lim.pose_timeout} s)")
        for name, m in zip(self.names, missed):
            if m > lim.max_missed_frames:
                raise self.trip(f"marker of {name} lost for {m} frames")
        if lim.arena is not None:
            edge = lim.arena - lim.arena_margin
            for name, p in zip(self.names, poses):
                if p is not None and (abs(p[0]) > edge or abs(p[1]) > edge):
                    raise self.trip(f"{name} left the arena at ({p[0]:.3f}, {p[1]:.3f}) m (edge ±{edge:.3f} m)")

    def check_alive(self) -> None:
        """The liveness query: read the battery of every robot whose last good reply is
        ``liveness_interval`` old or more, giving up at ``last reply + link_silence`` (wall
        time, :func:`time.monotonic`); a robot that has not answered by then is lost:
        stop all and raise :class:`SafetyStop` naming it. Readings must be plausible."""
        lim = self.limits
        for name, link in zip(self.names, self.links):
            if link is None:
                continue
            last = link.last_reply
            if last is not None and time.monotonic() - last < lim.liveness_interval:
                continue
            deadline = None if last is None else last + lim.link_silence
            try:
                link.battery_mv(deadline=deadline)
            except LinkError as err:
                silent = "" if last is None else f"no good reply for {time.monotonic() - last:.3f} s: "
                raise self.trip(f"link error on {name}: {silent}{err}") from err

    def check_battery(self) -> dict[str, int]:
        """Read every link's battery (mV); stop all and raise below ``battery_min_mv``."""
        readings = {}
        for name, link in zip(self.names, self.links):
            if link is None:
                continue
            try:
                mv = link.battery_mv()
            except LinkError as err:
                raise self.trip(f"link error on {name}: {err}") from err
            readings[name] = mv
            if mv < self.limits.battery_min_mv:
                raise self.trip(f"low battery on {name}: {mv} mV (minimum {self.limits.battery_min_mv:.0f} mV)")
        if self.log is not None:
            self.log.write("event", self.clock.now(), what="battery", mv=readings)
        return readings


class Watchdog:
    """Stops every robot if :meth:`kick` is not called within ``timeout`` seconds of the clock.

    A thread polls every ``timeout / 5`` s of wall time; after firing it stays
    quiet until kicked again (and :attr:`fired` holds the count). It does not fire
    while a safety stop is in force (``safety.tripped``): the robots are already
    stopped, the env refuses to move until reset, and the trip's reason stays the
    one reported.
    """

    def __init__(self, safety: Safety, timeout: float, clock: Any) -> None:
        self.safety = safety
        self.timeout = float(timeout)
        self.clock = clock
        self._last = clock.now()
        self._armed = False
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.fired = 0
        self._thread: threading.Thread | None = None

    def start(self) -> Watchdog:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="robot-watchdog", daemon=True)
            self._thread.start()
        return self

    def kick(self) -> None:
        """The loop is alive: restart the timeout and arm the dog."""
        with self._lock:
            self._last = self.clock.now()
            self._armed = True

    def disarm(self) -> None:
        with self._lock:
            self._armed = False

    def _run(self) -> None:
        poll = max(self.timeout / 5.0, 0.005)
        while not self._stop.wait(poll):
            with self._lock:
                late = self._armed and self.clock.now() - self._last > self.timeout
                if late:
                    self._armed = False
                    late = not self.safety.tripped
            if late:
                self.fired += 1
                self.safety.tripped = f"watchdog: no step for more than {self.timeout} s"
                self.safety.stop_all(self.safety.tripped)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
