"""An emulated Pololu 3pi speaking the serial-slave protocol over a pty or TCP.

:class:`Emulated3pi` parses the byte stream exactly like the slave firmware
(command byte ≥ 0x80, data bytes < 0x80, a byte ≥ 0x80 where data is expected
starts a new command, 0x00 where a command is expected is ignored), answers
queries, and drives two emulated motors:

* motor byte → rim speed by the affine motor curve of a
  :class:`~formation_env.hardware.wheels.WheelCalibration` (the robot's "true"
  calibration; ``speed = k · max(0, byte − b0)``, times the wheel's direction);
* then :class:`formation_env.robot.DriveModel` (saturation, dead band, first-order
  lag of the robot's :class:`~formation_env.robot.RobotParams`) and exact arcs
  (:func:`formation_env.geometry.unicycle_arc`) in substeps of ``substep`` seconds.

Time comes from a clock (:mod:`formation_env.hardware.clock`): the pose is
advanced to ``clock.now()`` when a motor command arrives and when
:meth:`advance_to` is called (by :class:`~formation_env.hardware.camera.SimulatedCamera`).

Every byte received is recorded (:attr:`received`, with clock times in
:attr:`events`), dropped or not. Faults, all deterministic:

=============================== ==========================================================
hook                            fault
=============================== ==========================================================
:attr:`drop_probability`,       lose received bytes (at random, seeded; the next ``n``)
:meth:`drop_next`
:attr:`silent`                  never reply (commands are still obeyed)
:attr:`reply_delay`             send each reply this many seconds (wall time) after its
                                command arrived; commands are still obeyed at once
:attr:`reply_limit`,            cut every reply / the next ``count`` replies to their first
:meth:`truncate_next`           bytes (the rest is never sent)
:meth:`send_garbage`            write bytes to the master now, unasked
:attr:`garbage_before_reply`,   prefix the next reply / every reply with bytes
:attr:`garbage_every_reply`
:attr:`parse_delay`             a busy robot: wait this long (s, wall time) before parsing each
                                chunk of received bytes (they are recorded when parsed)
:meth:`vanish`                  the port disappears for good (pty closed, TCP connection and
                                listener closed); the robot keeps its last motor speeds, as
                                the firmware has no watchdog
=============================== ==========================================================

:meth:`report_to` makes a robot append its motor state to a file (one JSON line per
command that changes it: ``{"name", "left", "right", "wall"}``, signed bytes, the wall
time in s), written as the byte arrives, so another process can read what the motors
were last told even after the bridge's process was killed.

Delayed replies leave in order; a reply is cut (truncation) before its garbage
prefix is added, so the garbage is always sent whole.

:class:`EmulatedFleet` keeps several robots on one clock; :class:`FleetClock` is
the clock for the bridge's side of an emulated run: it lets time pass only after
every robot has parsed every byte written to it, so a command written at clock
time ``t`` takes effect at ``t`` even when a
:class:`~formation_env.hardware.clock.SimulatedClock` then jumps ahead.
"""

from __future__ import annotations

import json
import os
import random
import select
import socket
import threading
import time
import tty
from collections import deque
from typing import Any

from formation_env.geometry import unicycle_arc
from formation_env.hardware.clock import RealClock
from formation_env.hardware.link import (
    AUTO_CALIBRATE,
    BATTERY,
    CALIBRATE,
    CALIBRATED_SENSORS,
    CLEAR_LCD,
    LCD_GOTO,
    LINE_POSITION,
    M1_BACKWARD,
    M1_FORWARD,
    M2_BACKWARD,
    M2_FORWARD,
    PLAY_MUSIC,
    PRINT,
    RAW_SENSORS,
    RESET_CALIBRATION,
    SIGNATURE,
    START_PID,
    STOP_PID,
    TRIMPOT,
)
from formation_env.hardware.wheels import WheelCalibration
from formation_env.robot import DriveModel, RobotParams, body_velocity

#: fixed data length of each command; ``None``: a length byte then that many bytes
DATA_LENGTH: dict[int, int | None] = {
    SIGNATURE: 0, RAW_SENSORS: 0, CALIBRATED_SENSORS: 0, TRIMPOT: 0, BATTERY: 0, PLAY_MUSIC: None,
    CALIBRATE: 0, RESET_CALIBRATION: 0, LINE_POSITION: 0, CLEAR_LCD: 0, PRINT: None, LCD_GOTO: 2,
    AUTO_CALIBRATE: 0, START_PID: 5, STOP_PID: 0, M1_FORWARD: 1, M1_BACKWARD: 1, M2_FORWARD: 1, M2_BACKWARD: 1,
}


def parse_commands(data: bytes) -> list[tuple[int, bytes]]:
    """Split a byte stream into ``(command, data)`` the way the firmware reads it
    (incomplete commands are dropped; used to assert on what a robot received)."""
    out: list[tuple[int, bytes]] = []
    cmd: int | None = None
    buf = bytearray()
    need: int | None = 0
    for b in data:
        if b >= 0x80:
            cmd, buf = b, bytearray()
            need = DATA_LENGTH.get(b, 0)
            if need == 0:
                out.append((cmd, b""))
                cmd = None
            continue
        if cmd is None:
            continue
        buf.append(b)
        total = 1 + buf[0] if need is None else need
        if len(buf) >= total:
            out.append((cmd, bytes(buf)))
            cmd = None
    return out


def stops_in(data: bytes) -> int:
    """How many times both motors were set to 0 in the byte stream (a left-0 followed by a right-0)."""
    count, left_zero = 0, False
    for cmd, payload in parse_commands(data):
        if cmd in (M1_FORWARD, M1_BACKWARD):
            left_zero = payload == b"\x00"
        elif cmd in (M2_FORWARD, M2_BACKWARD):
            if left_zero and payload == b"\x00":
                count += 1
            left_zero = False
        elif cmd in (SIGNATURE, STOP_PID):
            count += 1
    return count


class Emulated3pi:
    """One emulated robot (see the module docstring). Start it with :meth:`start_pty` or
    :meth:`start_tcp`, which return the URL for :class:`~formation_env.hardware.link.Link`.

    Args:
        pose: start pose ``(x, y, θ)`` (m, rad).
        robot: drive physics (lag, dead band, wheel base, wheel limit).
        calibration: the motors' true byte curve (defaults: the bridge's default calibration).
        clock: time source (s); a :class:`~formation_env.hardware.clock.SimulatedClock` in tests.
        substep: integration step (s).
        signature: reply to 0x81 (6 ASCII bytes).
        battery_mv: reply to 0xB1 (mV).
        seed: seed of the byte-drop randomness.
    """

    def __init__(
        self,
        pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
        *,
        robot: RobotParams | None = None,
        calibration: WheelCalibration | None = None,
        clock: Any = None,
        substep: float = 0.01,
        signature: bytes = b"3pi1.1",
        battery_mv: int = 4900,
        seed: int = 0,
        name: str = "3pi",
    ) -> None:
        self.name = name
        self.robot = robot or RobotParams(wheel_speed_max=1.0)
        self.calibration = calibration or WheelCalibration(wheel_base=self.robot.wheel_base)
        self.clock = clock or RealClock()
        self.substep = float(substep)
        self.signature = bytes(signature)
        self.battery_mv = int(battery_mv)
        self.x, self.y, self.theta = (float(p) for p in pose)
        self._drive = DriveModel(self.robot, 1, self.substep)
        self._t = self.clock.now()
        self.left_byte = 0  #: signed, as commanded (sign = direction byte)
        self.right_byte = 0
        # recording and faults
        self.received = bytearray()
        self.events: list[tuple[float, int]] = []
        self.replies = bytearray()
        self.bad_commands = 0
        self.lcd = ""
        self.drop_probability = 0.0
        self._drop_next = 0
        self.silent = False
        self.reply_delay = 0.0
        self.parse_delay = 0.0
        self.reply_limit: int | None = None
        self._truncate: list[int] = []  # kept lengths of the next replies
        self.garbage_before_reply = b""
        self.garbage_every_reply = b""
        self.vanished = False
        self._outbox: deque[tuple[float, bytes]] = deque()  # (wall time due, bytes), in order
        self._rng = random.Random(seed)
        # parser state
        self._cmd: int | None = None
        self._data = bytearray()
        # transport
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._fd: int | None = None
        self._slave_fd: int | None = None
        self._server: socket.socket | None = None
        self._conn: socket.socket | None = None
        self.url: str | None = None
        self._report_fd: int | None = None

    # --- transports -----------------------------------------------------------------------
    def start_pty(self) -> str:
        """Serve on a new pty; returns the device path of its other end."""
        master, slave = os.openpty()
        tty.setraw(slave)
        tty.setraw(master)
        self._fd, self._slave_fd = master, slave
        self.url = os.ttyname(slave)
        self._start(self._serve_fd)
        return self.url

    def start_tcp(self, host: str = "127.0.0.1", port: int = 0) -> str:
        """Serve on a TCP socket; returns ``socket://host:port``."""
        server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        server.bind((host, port))
        server.listen(1)
        self._server = server
        self.url = f"socket://{host}:{server.getsockname()[1]}"
        self._start(self._serve_tcp)
        return self.url

    def report_to(self, path: str) -> None:
        """Append the motor state to ``path`` after every motor-changing command (see the
        module docstring); one ``write`` per line on an ``O_APPEND`` file, so robots may share it."""
        self._report_fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        self._report()

    def _report(self) -> None:
        if self._report_fd is not None:
            line = json.dumps({"name": self.name, "left": self.left_byte, "right": self.right_byte,
                               "wall": time.time()})
            try:
                os.write(self._report_fd, (line + "\n").encode())
            except OSError:
                pass

    def _start(self, target) -> None:
        self._thread = threading.Thread(target=target, name=f"emulated-{self.name}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        for fd in (self._fd, self._slave_fd):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._fd = self._slave_fd = None
        for s in (self._conn, self._server):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
        self._conn = self._server = None
        if self._report_fd is not None:
            try:
                os.close(self._report_fd)
            except OSError:
                pass
            self._report_fd = None

    def __enter__(self) -> Emulated3pi:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _serve_fd(self) -> None:
        fd = self._fd

        def write(out: bytes) -> None:
            os.write(fd, out)

        while not self._stop.is_set():
            try:
                self._flush_due(write)
                ready, _, _ = select.select([fd], [], [], self._poll_interval())
                if not ready:
                    continue
                data = os.read(fd, 256)
            except OSError:
                return
            if data:
                self._feed(data)
                self._flush_due(write)

    def _serve_tcp(self) -> None:
        server = self._server
        server.settimeout(0.05)
        while not self._stop.is_set():
            try:
                conn, _ = server.accept()
            except (socket.timeout, OSError):
                continue
            self._conn = conn
            while not self._stop.is_set():
                try:
                    self._flush_due(conn.sendall)
                    conn.settimeout(self._poll_interval())
                    data = conn.recv(256)
                except socket.timeout:
                    continue
                except OSError:
                    break
                if not data:
                    break
                self._feed(data)
                try:
                    self._flush_due(conn.sendall)
                except OSError:
                    break
            try:
                conn.close()
            except OSError:
                pass
            self._conn = None

    def _poll_interval(self) -> float:
        """How long the serve loop may wait for input (s): until the next delayed reply is due."""
        with self._lock:
            if not self._outbox:
                return 0.02
            return min(0.02, max(self._outbox[0][0] - time.monotonic(), 0.0005))

    def _flush_due(self, write) -> None:
        """Send the replies whose time has come, in order."""
        while True:
            with self._lock:
                if not self._outbox or self._outbox[0][0] > time.monotonic():
                    return
                _, out = self._outbox.popleft()
                self.replies += out
            write(out)

    # --- faults -------------------------------------------------------------------------
    def truncate_next(self, keep: int, count: int = 1) -> None:
        """Cut each of the next ``count`` replies to its first ``keep`` bytes."""
        with self._lock:
            self._truncate += [int(keep)] * int(count)

    def vanish(self) -> None:
        """The port disappears for good: the serve thread ends and the pty or TCP socket
        (connection and listener) is closed under the link. The robot is untouched: its motors
        keep their last speeds (no watchdog), and :attr:`vanished` is set."""
        self.vanished = True
        self.close()

    def drop_next(self, n: int) -> None:
        """Lose the next ``n`` received bytes (they are still recorded in :attr:`received`)."""
        with self._lock:
            self._drop_next += int(n)

    def send_garbage(self, data: bytes = b"\x13\x37\xfe\x00garbage") -> None:
        """Write bytes to the master now, unasked."""
        self._write_out(bytes(data))

    def _write_out(self, data: bytes) -> None:
        try:
            if self._fd is not None:
                os.write(self._fd, data)
            elif self._conn is not None:
                self._conn.sendall(data)
        except OSError:
            pass

    # --- protocol -----------------------------------------------------------------------
    def _feed(self, data: bytes) -> None:
        """Parse received bytes; replies go to the outbox (sent by the serve loop when due)."""
        if self.parse_delay > 0:
            time.sleep(self.parse_delay)
        for b in data:
            with self._lock:
                now = self.clock.now()
                self.received.append(b)
                self.events.append((now, b))
                if self._drop_next > 0:
                    self._drop_next -= 1
                    continue
                if self.drop_probability > 0 and self._rng.random() < self.drop_probability:
                    continue
                reply = self._byte(b, now)
                if not reply or self.silent:
                    continue
                if self._truncate:
                    reply = reply[: self._truncate.pop(0)]
                if self.reply_limit is not None:
                    reply = reply[: self.reply_limit]
                out = self.garbage_before_reply + self.garbage_every_reply + reply
                self.garbage_before_reply = b""
                due = time.monotonic() + self.reply_delay
                if self._outbox:
                    due = max(due, self._outbox[-1][0])  # replies leave in order
                self._outbox.append((due, out))

    def _byte(self, b: int, now: float) -> bytes:
        if b >= 0x80:  # a command byte, even where data was expected
            if b not in DATA_LENGTH:
                self.bad_commands += 1  # "Bad cmd" on the LCD and a beep
                self.lcd = "Bad cmd"
                self._cmd = None
                return b""
            self._cmd, self._data = b, bytearray()
            if DATA_LENGTH[b] == 0:
                return self._execute(now)
            return b""
        if self._cmd is None:
            return b""  # 0x00 (or any data byte) where a command is expected is ignored
        self._data.append(b)
        need = DATA_LENGTH[self._cmd]
        if need is None:
            need = 1 + self._data[0]
        if len(self._data) >= need:
            return self._execute(now)
        return b""

    def _execute(self, now: float) -> bytes:
        cmd, data = self._cmd, bytes(self._data)
        self._cmd, self._data = None, bytearray()
        if cmd in (M1_FORWARD, M1_BACKWARD, M2_FORWARD, M2_BACKWARD):
            self._advance_locked(now)
            speed = data[0] if cmd in (M1_FORWARD, M2_FORWARD) else -data[0]
            if cmd in (M1_FORWARD, M1_BACKWARD):
                self.left_byte = speed
            else:
                self.right_byte = speed
            self._report()
            return b""
        if cmd in (SIGNATURE, STOP_PID):
            self._advance_locked(now)
            self.left_byte = self.right_byte = 0
            self._report()
            return self.signature if cmd == SIGNATURE else b""
        if cmd == BATTERY:
            return int(self.battery_mv).to_bytes(2, "little")
        if cmd == TRIMPOT:
            return (512).to_bytes(2, "little")
        if cmd == LINE_POSITION:
            return (2000).to_bytes(2, "little")
        if cmd in (RAW_SENSORS, CALIBRATED_SENSORS, CALIBRATE):
            return bytes(10)
        if cmd == AUTO_CALIBRATE:
            return b"c"
        if cmd == CLEAR_LCD:
            self.lcd = ""
        elif cmd == PRINT:
            self.lcd = data[1:].decode("ascii", "replace")
        return b""

    # --- physics ------------------------------------------------------------------------
    def wheel_speed_commands(self) -> tuple[float, float]:
        """Rim speeds ``(v_R, v_L)`` (m/s) the current bytes ask of the motors."""
        cal = self.calibration
        vl = cal.left_direction * (1 if self.left_byte >= 0 else -1) * cal.speed_for(self.left_byte)
        vr = cal.right_direction * (1 if self.right_byte >= 0 else -1) * cal.speed_for(self.right_byte)
        return vr, vl

    def _advance_locked(self, t: float) -> None:
        h = self.substep
        while self._t + h <= t + 1e-12:
            vr, vl = self.wheel_speed_commands()
            v, w = body_velocity(vr, vl, self.robot.wheel_base)
            (v_act,), (w_act,) = self._drive.step([v], [w])
            self.x, self.y, self.theta = unicycle_arc(self.x, self.y, self.theta, v_act, w_act, h)
            self._t += h

    def advance_to(self, t: float | None = None) -> tuple[float, float, float]:
        """Integrate the motion up to clock time ``t`` (default: now); returns the pose."""
        with self._lock:
            self._advance_locked(self.clock.now() if t is None else t)
            return self.x, self.y, self.theta

    @property
    def pose(self) -> tuple[float, float, float]:
        with self._lock:
            return self.x, self.y, self.theta

    def set_pose(self, pose: tuple[float, float, float]) -> None:
        """Put the robot somewhere (a person carrying it)."""
        with self._lock:
            self.x, self.y, self.theta = (float(p) for p in pose)

    @property
    def moving(self) -> bool:
        """A motor byte is non-zero."""
        return self.left_byte != 0 or self.right_byte != 0

    def wait_received(self, n: int, timeout: float = 1.0) -> bool:
        """Wait (wall time) until at least ``n`` bytes have arrived; False on timeout, and at
        once if the port has vanished (nothing more can arrive)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if len(self.received) >= n:
                    return True
            if self.vanished:
                return False
            time.sleep(0.0002)
        return False

    def stops_received(self) -> int:
        """Stop commands in everything received (see :func:`stops_in`)."""
        with self._lock:
            return stops_in(bytes(self.received))


class EmulatedFleet:
    """Several emulated robots on one clock; :meth:`sync` waits until each robot has every
    byte its link wrote (so simulated time stays causal)."""

    def __init__(self, robots: list[Emulated3pi]) -> None:
        self.robots = robots
        self.links: list[Any] = []

    def poses(self) -> list[tuple[float, float, float]]:
        self.sync()
        return [r.advance_to() for r in self.robots]

    def sync(self, timeout: float = 1.0) -> None:
        for robot, link in zip(self.robots, self.links):
            if link is not None:
                robot.wait_received(link.bytes_written, timeout)

    def close(self) -> None:
        for r in self.robots:
            r.close()


class FleetClock:
    """The clock of the bridge in an emulated run (see the module docstring): ``now()`` is the
    wrapped clock's; ``sleep``, ``sleep_until`` and ``advance`` first wait (wall time, at most
    ``EmulatedFleet.sync``'s timeout per robot) until every robot has every byte its link wrote."""

    def __init__(self, clock: Any, fleet: EmulatedFleet) -> None:
        self.clock = clock
        self.fleet = fleet

    @property
    def simulated(self) -> bool:
        return bool(getattr(self.clock, "simulated", False))

    def now(self) -> float:
        return self.clock.now()

    def sleep(self, seconds: float) -> None:
        self.fleet.sync()
        self.clock.sleep(seconds)

    def sleep_until(self, t: float) -> None:
        self.fleet.sync()
        self.clock.sleep_until(t)

    def advance(self, seconds: float) -> None:
        self.fleet.sync()
        self.clock.advance(seconds)
