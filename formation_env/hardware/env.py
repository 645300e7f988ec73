"""``RealFormationEnv``: the ``leader_follower_v0`` env on real (or emulated) 3pi robots.

It is :class:`formation_env.leader_follower_v0.LeaderFollowerEnv` with one
method overridden: :meth:`~RealFormationEnv._make_world` returns a
:class:`RobotWorld`. Spaces, observations, rewards, infos and metrics are built by
the simulator's code; the two envs differ only in where poses come from (a pose
source: camera, simulated camera, replay) and where wheel commands go (serial
links). Units: metres, seconds, radians.

Data path of one ``step``::

    policy (v, ω) ─► env drive stage (ideal: saturation only) ─► RobotWorld.step
        ─► safety clip ─► WheelMapper (bytes) ─► Link (serial) ─► pace to dt
        ─► pose source ─► x, y, θ ─► the env's observations, rewards, infos

* ``dynamics="real"`` (added to ``dynamics_choices()``); the env's own drive model is
  ideal (no lag, no dead band: the real motors have both).
* The leader: a leader program whose input ``u0`` is sent to the leader robot
  (when it has a link), or ``leader="external"`` with a :class:`LeaderInput`
  (keyboard, gamepad) polled once per step. A leader without a link (``links[0]
  = None``) is moved by someone else and only observed.
* ``reset(poses)`` **cannot teleport real robots**: it opens and checks the links
  (signature, battery), stops every robot, and reads the poses they are at. The
  poses the env asked for are logged next to the actual ones.
* Safety (:mod:`formation_env.hardware.safety`): every robot is stopped at the end
  of an episode, on ``close()``, on any exception or Ctrl-C in ``step``/``reset``,
  on stale poses, lost markers, link errors, a robot silent for ``link_silence``
  (0.2 s), leaving the arena, low battery, and by the watchdog thread if ``step`` is
  not called in time. A safety stop raises
  :class:`~formation_env.hardware.safety.SafetyStop`; the env stays stopped until reset.
* However the script ends, the robots are stopped: ``close()`` / ``with`` (stops sent,
  then confirmed by a reply to 0x81; re-entrant: a close cut short is completed by the
  next call, and SIGINT/SIGTERM/SIGHUP are held while it stops the robots), SIGTERM and
  SIGHUP (a handler installed with the first env raises
  :class:`~formation_env.hardware.safety.Terminated` in the main thread), an uncaught
  exception anywhere (an excepthook stops every live env first), and interpreter exit
  without ``close()`` (``weakref.finalize``, run by ``atexit``). SIGKILL and power loss
  cannot be handled: the robots keep their last command. The log's last record ``end``
  says why the run ended (``why``).
* Everything goes to a :class:`~formation_env.hardware.log.RunLog` as it happens; a
  step's ``command`` record is written before its first byte is sent.

Link faults (:mod:`formation_env.hardware.link`), by when they strike:

============= ==================================================================================
when          outcome
============= ==================================================================================
``reset``     every link is opened and handshaken on its own (the 0x81 handshake also stops
              the motors, so robots left moving by an earlier run are stopped even when another
              link fails); a link that cannot be opened, gives no valid signature or fails the
              battery read raises ``SafetyStop`` (``link error on <name>: …``) after stopping all
``step``      motor commands have no reply, so a failed *write* (port gone) raises ``SafetyStop``
              at once; after the motor commands, each robot whose last good reply is
              ``liveness_interval`` (40 ms) old is queried (battery, 2 bytes): one that stops
              replying, replies short, garbled, implausibly or too late raises ``SafetyStop``
              at most ``link_silence`` (0.2 s) after its last good reply
``close``     sends stops to all, then asks each for a reply to 0x81 (one attempt of the link's
              timeout) to confirm it, never raises; a robot whose stop cannot be written is named
              in the ``stop`` record and in ``summary()["unstopped"]``
============= ==================================================================================

Faults the link recovers from by retrying (garbage, a reply cut short once, a late
reply) raise nothing; each retry is logged as an ``event`` (``what="link retry"``)
and counted in ``summary()["link_retries"]``. The log's last record is ``end``,
whose summary names the trip reason (``tripped``) and any robot left unstopped.
"""

from __future__ import annotations

import math
import signal
import sys
import threading
import weakref
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

from formation_env.hardware.camera import PoseFrame
from formation_env.hardware.clock import RealClock
from formation_env.hardware.link import LinkError
from formation_env.hardware.safety import Safety, SafetyLimits, SafetyStop, Terminated, Watchdog
from formation_env.hardware.wheels import WheelCalibration, WheelMapper, ideal_robot
from formation_env.leader_follower_v0 import LeaderFollowerEnv

#: signals that end a run; SIGTERM and SIGHUP get a handler raising :class:`Terminated`
END_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
_LIVE: weakref.WeakSet = weakref.WeakSet()  # envs not yet closed (for the excepthook)
_hooks_installed = False


def describe_end(err: BaseException) -> str:
    """The log's words for what ended a run: ``SIGINT``, ``SIGTERM``, ``ValueError: …``."""
    if isinstance(err, Terminated):
        return err.signame
    if isinstance(err, KeyboardInterrupt):
        return "SIGINT (KeyboardInterrupt" + (f": {err})" if str(err) else ")")
    return f"{type(err).__name__}: {err}"


def _on_terminate(signum: int, frame: Any) -> None:
    """SIGTERM / SIGHUP: raise :class:`Terminated` in the main thread while a run is live;
    with none live, do what the signal does by default."""
    if not len(_LIVE):
        signal.signal(signum, signal.SIG_DFL)
        signal.raise_signal(signum)
        return
    raise Terminated(signum)


def _excepthook(kind: type, value: BaseException, tb: Any, _previous: Any = None) -> None:
    """An exception nobody caught (anywhere in the user's script): stop every live run first."""
    for env in list(_LIVE):
        env._end(f"uncaught {describe_end(value)}")
    (_previous or sys.__excepthook__)(kind, value, tb)


def _install_hooks() -> None:
    """Once per process, from the main thread: SIGTERM/SIGHUP handlers (where the default is in
    force) and the excepthook; interpreter exit is covered by each env's ``weakref.finalize``."""
    global _hooks_installed
    if _hooks_installed or threading.current_thread() is not threading.main_thread():
        return
    _hooks_installed = True
    for sig in (signal.SIGTERM, signal.SIGHUP):
        if signal.getsignal(sig) is signal.SIG_DFL:
            signal.signal(sig, _on_terminate)
    previous = sys.excepthook
    sys.excepthook = lambda kind, value, tb: _excepthook(kind, value, tb, previous)


@contextmanager
def _signals_deferred() -> Iterator[None]:
    """Hold SIGINT/SIGTERM/SIGHUP while the robots are being stopped (a second Ctrl-C must not
    abort the stop); a signal that came meanwhile is raised after, as it would have been."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    saved = {sig: signal.getsignal(sig) for sig in END_SIGNALS}
    for sig in END_SIGNALS:
        signal.signal(sig, lambda signum, frame: pending.append(signum))
    try:
        yield
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)
        if pending:
            if pending[0] == signal.SIGINT:
                raise KeyboardInterrupt
            raise Terminated(pending[0])


def _stop_at_exit(safety: Safety, log: Any, clock: Any, why: str) -> None:
    """``weakref.finalize`` callback of an env never closed (interpreter exit, or garbage
    collection): stop every robot and end the log. Holds no reference to the env."""
    safety.stop_all(why, confirm=True)
    if log is not None:
        log.write("end", clock.now(), why=why,
                  summary={"tripped": safety.tripped, "unstopped": sorted(safety.unstopped)})
        log.close()


class LeaderInput:
    """An operator's leader command source: ``poll() -> (v0, ω0)`` (m/s, rad/s), once per step."""

    def start(self) -> None:
        """Acquire the device (called at reset)."""

    def poll(self) -> tuple[float, float]:
        raise NotImplementedError

    def close(self) -> None:
        """Release the device."""


class ScriptedInput(LeaderInput):
    """``f(t) -> (v0, ω0)`` on the run's clock (s), starting at 0 on every ``start()``."""

    def __init__(self, f: Callable[[float], tuple[float, float]], clock: Any = None) -> None:
        self.f, self.clock = f, clock or RealClock()
        self._t0 = self.clock.now()

    def start(self) -> None:
        self._t0 = self.clock.now()

    def poll(self) -> tuple[float, float]:
        return self.f(self.clock.now() - self._t0)


class KeyboardInput(LeaderInput):
    """Terminal keys: ``w``/``s`` speed up/down by ``dv`` (m/s), ``a``/``d`` turn left/right by
    ``dw`` (rad/s), space stops. Reads stdin without blocking (POSIX terminals)."""

    def __init__(self, dv: float = 0.02, dw: float = 0.2, v_bound: float = 0.3, omega_bound: float = 1.5) -> None:
        self.dv, self.dw, self.v_bound, self.omega_bound = dv, dw, v_bound, omega_bound
        self.v = self.w = 0.0
        self._saved = None

    def start(self) -> None:
        import sys
        import termios
        import tty

        self.v = self.w = 0.0
        if sys.stdin.isatty():
            self._saved = termios.tcgetattr(sys.stdin)
            tty.setcbreak(sys.stdin.fileno())

    def poll(self) -> tuple[float, float]:
        import os
        import select
        import sys

        while sys.stdin.isatty() and select.select([sys.stdin], [], [], 0)[0]:
            key = os.read(sys.stdin.fileno(), 1).decode(errors="ignore").lower()
            if key == "w":
                self.v += self.dv
            elif key == "s":
                self.v -= self.dv
            elif key == "a":
                self.w += self.dw
            elif key == "d":
                self.w -= self.dw
            elif key == " ":
                self.v = self.w = 0.0
        self.v = max(-self.v_bound, min(self.v_bound, self.v))
        self.w = max(-self.omega_bound, min(self.omega_bound, self.w))
        return self.v, self.w

    def close(self) -> None:
        if self._saved is not None:
            import sys
            import termios

            termios.tcsetattr(sys.stdin, termios.TCSADRAIN, self._saved)
            self._saved = None


class RobotWorld:
    """The env's world on real robots: ``reset(poses)``, ``step(v, ω)``, ``x, y, theta``, ``close()``.

    Args:
        names: robot names, leader first.
        links: a :class:`~formation_env.hardware.link.Link` per robot, ``None`` for one not driven.
        mappers: a :class:`~formation_env.hardware.wheels.WheelMapper` per robot.
        source: pose source (``read() -> PoseFrame``).
        safety: the run's :class:`~formation_env.hardware.safety.Safety`.
        clock: the run's clock (s); pacing and timestamps.
        dt: control period (s).
        log: the run's :class:`~formation_env.hardware.log.RunLog` (or None).
        reset_timeout: how long ``reset`` waits for every robot to be seen (s of the clock).
    """

    def __init__(self, names: Sequence[str], links: Sequence[Any], mappers: Sequence[WheelMapper], source: Any,
                 safety: Safety, clock: Any, dt: float, log: Any = None, reset_timeout: float = 2.0) -> None:
        self.names, self.links, self.mappers = list(names), list(links), list(mappers)
        self.n = len(self.names)
        self.source, self.safety, self.clock, self.dt, self.log = source, safety, clock, dt, log
        self.limits: SafetyLimits = safety.limits
        self.watchdog = Watchdog(safety, self.limits.watchdog_timeout, clock)
        self.reset_timeout = reset_timeout
        self.x = [0.0] * self.n
        self.y = [0.0] * self.n
        self.theta = [0.0] * self.n
        self.missed = [0] * self.n
        self.steps = 0
        self.overruns = 0
        self.battery: dict[str, int] = {}
        self.frame: PoseFrame | None = None
        self._next = 0.0
        self._started = False
        self.closed = False

    # --- world API ------------------------------------------------------------------------
    def reset(self, poses: Sequence[tuple[float, float, float]]) -> None:
        """Real robots cannot be teleported: check the links, stop every robot and read where
        they are; ``poses`` (what the env asked for) are only logged."""
        safety = self.safety
        self.watchdog.disarm()
        self.closed = False
        try:
            # every link on its own: one dead link must not keep the robots after it unstopped
            errors: list[tuple[str, LinkError]] = []
            for name, link in zip(self.names, self.links):
                if link is not None:
                    try:
                        link.open()
                        link.handshake()  # 0x81 also stops the motors
                    except LinkError as err:
                        errors.append((name, err))
            if errors:
                raise safety.trip("; ".join(f"link error on {name}: {err}" for name, err in errors)) \
                    from errors[0][1]
            safety.stop_all("reset")
            safety.tripped = None
            if self.links and any(link is not None for link in self.links):
                self.battery = safety.check_battery()
            if not self._started:
                self.source.start()
                self._started = True
            deadline = self.clock.now() + self.reset_timeout
            while True:
                frame = self.source.read()
                if all(p is not None for p in frame.poses[: self.n]):
                    break
                if self.clock.now() >= deadline:
                    missing = [n for n, p in zip(self.names, frame.poses) if p is None]
                    raise safety.trip(f"reset: no pose of {missing} within {self.reset_timeout} s")
                self.clock.sleep(self.dt)
            self._take(frame, count_missed=False)
            self.missed = [0] * self.n
            self.steps = 0
            safety.check_frame(self.clock.now(), frame.t, frame.poses, self.missed)
        except SafetyStop:
            raise
        except BaseException as err:
            safety.trip(f"{type(err).__name__} during reset: {err}")
            raise
        if self.log is not None:
            self.log.write("reset", self.clock.now(), poses=self.poses(), requested=[list(p) for p in poses],
                           battery=self.battery)
        self._next = self.clock.now()
        self.watchdog.start()
        self.watchdog.kick()

    def step(self, v: Sequence[float], omega: Sequence[float]) -> None:
        """Send every driven robot its body velocity ``(v_i, ω_i)`` as motor bytes, wait for the
        end of the control period, and read the poses."""
        safety = self.safety
        if safety.tripped:
            raise SafetyStop(f"robots are stopped ({safety.tripped}); reset first")
        self.watchdog.kick()
        now = self.clock.now()
        commands: list[Any] = []
        for i, link in enumerate(self.links):
            if link is None:
                commands.append(None)
                continue
            vi, wi = self.limits.clip(float(v[i]), float(omega[i]))
            cmd = self.mappers[i].command(vi, wi)
            commands.append({"v": vi, "omega": wi, "bytes": [cmd.left, cmd.right]})
        # write-ahead: the log holds every byte before it is sent (a kill in between logs a
        # command that some robots never got, never the other way round)
        if self.log is not None:
            self.log.write("command", now, step=self.steps + 1, robots=commands)
        reached: list[str] = []
        for name, link, command in zip(self.names, self.links, commands):
            if link is None:
                continue
            try:
                link.motors(*command["bytes"])
            except LinkError as err:
                if self.log is not None:
                    self.log.write("event", self.clock.now(), what="command failed", step=self.steps + 1,
                                   failed={name: str(err)}, reached=reached)
                raise safety.trip(f"link error on {name}: {err}") from err
            reached.append(name)
        self.steps += 1
        # liveness (motor commands have no reply): a silent robot stops the run within
        # ``limits.link_silence`` of its last good reply; the query's wait falls in the pacing sleep
        safety.check_alive()
        # pace: one control period from the previous deadline
        self._next += self.dt
        if self.clock.now() > self._next + self.dt:  # more than a period late: start again from now
            self.overruns += 1
            if self.log is not None:
                self.log.write("event", self.clock.now(), what="overrun", late=self.clock.now() - self._next)
            self._next = self.clock.now()
        self.clock.sleep_until(self._next)
        frame = self.source.read()
        self._take(frame)
        if self.log is not None:
            self.log.write("poses", self.clock.now(), step=self.steps, t_capture=frame.t,
                           poses=[None if p is None else list(p) for p in frame.poses], used=self.poses())
        safety.check_frame(self.clock.now(), frame.t, frame.poses, self.missed)
        every = self.limits.battery_every
        if every and self.steps % every == 0 and any(link is not None for link in self.links):
            self.battery = safety.check_battery()

    def close(self, reason: str = "close") -> None:
        """Stop every robot (sent, then confirmed by a reply where the link allows), stop the
        watchdog, close the links and the pose source. Re-entrant and complete: every call
        first stops every robot again, and a call interrupted half-way (a second Ctrl-C) leaves
        the rest to the next one; :attr:`closed` is set only when everything is done."""
        if self.closed:
            return
        self.safety.stop_all(reason, confirm=True)
        self.watchdog.close()
        for link in self.links:
            if link is not None:
                link.close()
        try:
            self.source.close()
        finally:
            self._started = False
        self.closed = True

    # --- helpers --------------------------------------------------------------------------
    def _take(self, frame: PoseFrame, count_missed: bool = True) -> None:
        """Adopt a frame's poses; a robot not seen keeps its last pose and counts a miss."""
        self.frame = frame
        for i in range(self.n):
            p = frame.poses[i] if i < len(frame.poses) else None
            if p is None:
                if count_missed:
                    self.missed[i] += 1
                continue
            self.missed[i] = 0
            self.x[i], self.y[i], self.theta[i] = float(p[0]), float(p[1]), float(p[2])

    def poses(self) -> list[list[float]]:
        return [[x, y, t] for x, y, t in zip(self.x, self.y, self.theta)]


class RealFormationEnv(LeaderFollowerEnv):
    """``leader_follower_v0`` on real robots (see the module docstring).

    Args:
        links: one :class:`~formation_env.hardware.link.Link` per robot, leader first
            (``None`` for a leader moved by someone else).
        pose_source: a camera, :class:`~formation_env.hardware.camera.SimulatedCamera` or
            :class:`~formation_env.hardware.camera.ReplaySource`.
        calibrations: per robot :class:`~formation_env.hardware.wheels.WheelCalibration`
            (default: the 3pi defaults).
        names: robot names (default ``leader``, ``follower_1``, …).
        limits: :class:`~formation_env.hardware.safety.SafetyLimits`; the action space is
            bounded by them too.
        clock: pacing and timestamps (s); :class:`~formation_env.hardware.clock.SimulatedClock`
            for faster-than-real-time runs against emulated robots.
        log: a :class:`~formation_env.hardware.log.RunLog` (recommended).
        leader_input: polled each step when ``leader="external"``.
        **env_kwargs: the keywords of ``leader_follower_v0`` (``formation``, ``leader``,
            ``max_cycles``, ``dt``, ``arena``, …); ``dynamics`` defaults to ``"real"``,
            ``robot`` to an ideal robot with the followers' calibrated wheel base.
    """

    extra_dynamics = ("real",)

    def __init__(self, links: Sequence[Any], pose_source: Any, *,
                 calibrations: Sequence[WheelCalibration] | None = None, names: Sequence[str] | None = None,
                 limits: SafetyLimits | None = None, clock: Any = None, log: Any = None,
                 leader_input: LeaderInput | None = None, **env_kwargs: Any) -> None:
        links = list(links)
        n = len(links)
        calibrations = list(calibrations) if calibrations is not None else [WheelCalibration()] * n
        if len(calibrations) != n:
            raise ValueError(f"{n} links but {len(calibrations)} calibrations")
        self.limits = limits or SafetyLimits()
        self.clock = clock or RealClock()
        self.run_log = log
        self.links = links
        self.pose_source = pose_source
        self.calibrations = calibrations
        self.leader_input = leader_input
        self.robot_names = list(names) if names is not None else ["leader"] + [f"follower_{k}" for k in range(1, n)]
        env_kwargs.setdefault("dynamics", "real")
        if "robot" not in env_kwargs:
            cal = calibrations[1] if n > 1 else calibrations[0]
            base = ideal_robot(cal)
            env_kwargs["robot"] = base.replace(v_max=min(base.v_max, self.limits.v_max),
                                               omega_max=min(base.omega_max, self.limits.omega_max))
        if self.limits.arena is not None:
            env_kwargs.setdefault("arena", self.limits.arena)
        self.safety = Safety(links, self.robot_names, self.limits, self.clock, log)
        if log is not None:
            for name, link in zip(self.robot_names, links):
                if link is not None:
                    link.on_retry = self._retry_logger(name)
        super().__init__(**env_kwargs)
        if self._n != n:
            raise ValueError(f"the formation has {self._n} robots but {n} links were given")
        if log is not None:
            log.write("header", self.clock.now(), meta=self._meta())
        self._causes: list[str] = []
        self._ended = False
        self._arm_exit_stop()

    def _arm_exit_stop(self) -> None:
        """Stop the robots however the script ends: SIGTERM/SIGHUP handlers, the excepthook,
        and a finalizer run at interpreter exit (or if the env is collected) without close()."""
        _install_hooks()
        _LIVE.add(self)
        self._finalizer = weakref.finalize(self, _stop_at_exit, self.safety, self.run_log, self.clock,
                                           "interpreter exit without close()")

    # --- the one override of the data path ----------------------------------------------------
    def _make_world(self) -> Any:
        if self.spec.dynamics != "real":
            return super()._make_world()
        mappers = [WheelMapper(c) for c in self.calibrations]
        return RobotWorld(self.robot_names, self.links, mappers, self.pose_source, self.safety, self.clock,
                          self.spec.dt, self.run_log)

    # --- safety around the API ------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None):
        """As the simulator's reset, but the robots stay where they are (see the module docstring)."""
        if self._ended:  # closed, used again: arm the exit stop again
            self._ended = False
            self._causes = []
            self._arm_exit_stop()
        try:
            if self.leader_input is not None:
                self.leader_input.start()
            return super().reset(seed=seed, options=options)
        except SafetyStop:
            raise
        except BaseException as err:
            self.safety.trip(f"{type(err).__name__} during reset: {err}")
            raise

    def step(self, actions: dict[str, Any]):
        """As the simulator's step; every robot is stopped on any exception (``SafetyStop`` for a
        safety reason, the original error otherwise) and at the end of the episode."""
        try:
            if self.leader_input is not None:
                self.set_leader_input(*self.leader_input.poll())
            result = super().step(actions)
        except SafetyStop as err:
            self._causes.append(f"safety stop: {err.reason}")
            raise
        except BaseException as err:  # KeyboardInterrupt, Terminated included
            self._causes.append(describe_end(err))
            if not self.safety.tripped:
                self.safety.trip(describe_end(err))
            raise
        if not self.agents:
            self._causes.append("episode end")
            self.safety.stop_all("episode end")
            if isinstance(self._world, RobotWorld):
                self._world.watchdog.disarm()
        return result

    def close(self, why: str | None = None) -> None:
        """Stop every robot and end the run: links, camera and log are closed. The log's last
        record (``end``) says why in ``why`` (``why`` given here, else what ended the episode
        or the step, then ``close()``). Safe to call again: a close interrupted half-way (a
        second Ctrl-C is held until the stop is done) is completed by the next call."""
        self._end(why or "close()")

    def _end(self, via: str) -> None:
        """The one way a run ends (close, ``with``, excepthook): stop, close, log ``end``."""
        if self._ended:
            return
        with _signals_deferred():
            why = "; ".join([*self._causes, via])
            done = False
            try:
                super().close()  # the world: stop (sent, confirmed), watchdog, links, pose source
                done = True
            finally:
                if self.leader_input is not None:
                    self.leader_input.close()
                if done:  # else the next close() (or the exit finalizer) finishes the job
                    if self.run_log is not None:
                        self.run_log.write("end", self.clock.now(), why=why, summary=self.summary())
                        self.run_log.close()
                    self._ended = True
                    self._finalizer.detach()
                    _LIVE.discard(self)

    def __enter__(self) -> RealFormationEnv:
        return self

    def __exit__(self, kind: type | None, value: BaseException | None, tb: object) -> None:
        self._end("with" if value is None else f"with, on {describe_end(value)}")

    # --- reporting ------------------------------------------------------------------------------
    def _retry_logger(self, name: str) -> Callable[[str], None]:
        def on_retry(message: str) -> None:
            self.run_log.write("event", self.clock.now(), what="link retry", robot=name, error=message)

        return on_retry

    def summary(self) -> dict[str, Any]:
        """Steps, final formation errors (m), stops sent, safety stops, the trip reason, robots left
        unstopped, link retries per robot, overruns, log path."""
        world = self._world
        errors = list(getattr(self, "_frame", None).local_errors) if getattr(self, "_frame", None) else []
        return {
            "steps": self._cycle,
            "time": self._cycle * self.spec.dt,
            "final_local_error": errors,
            "final_max_error": max(errors) if errors else math.nan,
            "stops_sent": sum(link.stops_sent for link in self.links if link is not None),
            "safety_stops": self.safety.stops,
            "tripped": self.safety.tripped,
            "unstopped": sorted(self.safety.unstopped),
            "link_retries": {name: link.retries_done for name, link in zip(self.robot_names, self.links)
                             if link is not None},
            "overruns": getattr(world, "overruns", 0),
            "watchdog_fired": getattr(getattr(world, "watchdog", None), "fired", 0),
            "log": None if self.run_log is None else str(self.run_log.path),
        }

    def _meta(self) -> dict[str, Any]:
        spec = self.spec
        return {
            "formation": spec.formation.name,
            "leader": repr(spec.leader),
            "dt": spec.dt,
            "max_cycles": spec.max_cycles,
            "arena": spec.arena,
            "robot": spec.robot.as_dict(),
            "robots": [
                {"name": name, "url": None if link is None else link.url, "calibration": vars(cal)}
                for name, link, cal in zip(self.robot_names, self.links, self.calibrations)
            ],
            "limits": vars(self.limits),
            "clock": "simulated" if getattr(self.clock, "simulated", False) else "real",
        }
