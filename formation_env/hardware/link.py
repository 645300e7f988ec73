"""The Pololu 3pi serial-slave protocol over one serial port (one port per robot).

The slave firmware takes a command byte (0x80–0xFF) followed by data bytes
(0x00–0x7F); multi-byte replies are little-endian; there is no checksum, no
address and no acknowledgement of motor commands. The master waits for a
command's whole reply before sending the next command. The firmware has **no
watchdog**: the motors keep their last speed until told otherwise, so the
caller must stop the robot itself (see :mod:`formation_env.hardware.safety`).

:class:`Link` opens its port with ``serial.serial_for_url``, so a device path
(``/dev/ttyUSB0``, a pty path), ``socket://host:port`` (a TCP emulator),
``loop://`` and ``spy://`` all work. Errors are :class:`LinkError`, and
:class:`LinkTimeout` when a reply does not arrive in time.

Resynchronisation: before every query the input buffer is discarded (stale or
garbage bytes), the signature reply is searched for in the byte stream (so
garbage before it is skipped), a reply followed by unexpected extra bytes is
treated as corrupt and the query is retried; a command byte always re-frames
the robot's parser (a byte ≥ 0x80 where data is expected is re-read as a
command), so a dropped data byte costs one command, not the link.

What each link fault does (a query is the signature or a sensor / battery read;
motor commands and stops are writes without a reply):

=============================== ============================================================
fault                           outcome
=============================== ============================================================
garbage before a reply,         skipped (signature) or retried (other queries): recovers
unasked garbage
a reply cut short, once         the attempt times out and is retried: recovers
a reply later than ``timeout``  the attempt times out and is retried; a reply that arrives
                                during a retry is taken as the retry's reply (the protocol
                                has no sequence numbers; the retry repeats the same command)
every attempt fails             :class:`LinkTimeout` (nothing or too little arrived) or
                                :class:`LinkError` (wrong signature, extra bytes), after
                                ``retries + 1`` attempts: about ``(retries + 1) · timeout``
a silent robot                  writes succeed (nothing to acknowledge them); the next query
                                raises :class:`LinkTimeout`
the port disappears             the next write or query raises :class:`LinkError` at once
                                (a pty or serial device fails the write; a TCP socket whose
                                other end closed is noticed by reading before every write)
=============================== ============================================================

A write never waits longer than ``timeout`` (pyserial's ``write_timeout``), and a
query never longer than about ``(retries + 1) · timeout``: no fault hangs the
caller. Every failed attempt that is retried is counted in ``retries_done`` and
reported to ``on_retry`` (the env logs it), so recovered faults stay visible.

Times are in seconds, voltages in millivolts / volts as named.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from formation_env.validation import integer, number

#: command bytes (Pololu 3pi serial slave)
SIGNATURE = 0x81
RAW_SENSORS = 0x86
CALIBRATED_SENSORS = 0x87
TRIMPOT = 0xB0
BATTERY = 0xB1
PLAY_MUSIC = 0xB3
CALIBRATE = 0xB4
RESET_CALIBRATION = 0xB5
LINE_POSITION = 0xB6
CLEAR_LCD = 0xB7
PRINT = 0xB8
LCD_GOTO = 0xB9
AUTO_CALIBRATE = 0xBA
START_PID = 0xBB
STOP_PID = 0xBC
M1_FORWARD = 0xC1  #: left motor forward
M1_BACKWARD = 0xC2  #: left motor backward
M2_FORWARD = 0xC5  #: right motor forward
M2_BACKWARD = 0xC6  #: right motor backward

#: signatures the bridge accepts (current firmware first)
SIGNATURES = (b"3pi1.1", b"3pi1.0")
SIGNATURE_LENGTH = 6
MAX_SPEED_BYTE = 127
BAUDRATE = 115200
#: battery readings (mV) four AAA cells can give: below 2.5 V the 3pi's regulator has long
#: browned out, above 7 V no AAA chemistry reaches (4 × 1.65 V fresh alkaline ≈ 6.6 V);
#: a reply outside is junk of the right length and is retried like a garbled one
BATTERY_PLAUSIBLE_MV = (2500, 7000)


class LinkError(Exception):
    """The serial link to a robot failed: cannot open, wrong signature, corrupt reply, I/O error."""


class LinkTimeout(LinkError):
    """A reply did not arrive within the link's timeout."""


def motor_bytes(left: int, right: int) -> bytes:
    """The 4 bytes setting both motors: signed speed bytes ``-127..127`` (sign = direction)."""
    for name, value in (("left", left), ("right", right)):
        if isinstance(value, bool) or not isinstance(value, int) or not -MAX_SPEED_BYTE <= value <= MAX_SPEED_BYTE:
            raise ValueError(f"{name} motor byte must be an integer in [-127, 127], got {value!r}")
    lcmd = M1_FORWARD if left >= 0 else M1_BACKWARD
    rcmd = M2_FORWARD if right >= 0 else M2_BACKWARD
    return bytes((lcmd, abs(left), rcmd, abs(right)))


#: the bytes of a stop: both motors forward at speed 0
STOP_BYTES = motor_bytes(0, 0)


def _battery_check(reply: bytes) -> str | None:
    """Why a battery reply is implausible, or None (see :data:`BATTERY_PLAUSIBLE_MV`)."""
    mv = int.from_bytes(reply, "little")
    lo, hi = BATTERY_PLAUSIBLE_MV
    return None if lo <= mv <= hi else f"implausible battery reading {mv} mV (4 AAA cells read {lo}–{hi} mV)"


class Link:
    """One robot's serial link.

    Args:
        url: anything ``serial.serial_for_url`` opens (device path, ``socket://``, ``loop://``).
        name: label used in messages.
        baudrate: 115200 for the slave firmware (and both ZIG-100B radios).
        timeout: how long to wait for a reply (s).
        retries: extra attempts of a query after a timeout or a corrupt reply.
        port: an already open pyserial-like object (tests); ``url`` is then only a label.

    Thread-safe: a lock serialises whole commands (the safety watchdog may stop the
    robot from its own thread). ``stops_sent`` counts stop commands written,
    ``bytes_written`` every byte written, ``retries_done`` failed attempts that were
    retried; ``on_retry(message)``, if set, is called for each of them.
    """

    def __init__(
        self,
        url: str,
        name: str | None = None,
        *,
        baudrate: int = BAUDRATE,
        timeout: float = 0.1,
        retries: int = 2,
        port: Any = None,
    ) -> None:

        number(f"link {name or url!r}: timeout (s)", timeout, positive=True)
        integer(f"link {name or url!r}: retries", retries, minimum=0)
        self.url = url
        self.name = name or url
        self.baudrate = baudrate
        self.timeout = float(timeout)
        self.retries = int(retries)
        self._port = port
        self._lock = threading.RLock()
        self.stops_sent = 0
        self.bytes_written = 0
        self.retries_done = 0
        self.on_retry: Callable[[str], None] | None = None
        self.signature: str | None = None
        #: ``time.monotonic()`` of the last complete, plausible reply (None: none yet)
        self.last_reply: float | None = None

    # --- port ---------------------------------------------------------------------------
    def open(self) -> Link:
        """Open the port (no-op if open)."""
        with self._lock:
            if self._port is not None and getattr(self._port, "is_open", True):
                return self
            import serial  # the hardware extra

            try:
                self._port = serial.serial_for_url(
                    self.url, baudrate=self.baudrate, timeout=self.timeout, write_timeout=self.timeout
                )
            except (serial.SerialException, OSError, ValueError) as err:
                raise LinkError(f"{self.name}: cannot open {self.url!r}: {err}") from err
            return self

    @property
    def is_open(self) -> bool:
        return self._port is not None and bool(getattr(self._port, "is_open", True))

    def close(self) -> None:
        """Stop the motors (best effort) and close the port."""
        with self._lock:
            if self._port is None:
                return
            try:
                self.stop()
            except LinkError:
                pass
            try:
                self._port.close()
            except Exception:  # noqa: BLE001 - closing must not raise
                pass
            self._port = None

    def __enter__(self) -> Link:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- raw I/O ------------------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        if self._port is None:
            raise LinkError(f"{self.name}: link is not open")
        self._check_hangup()
        try:
            n = self._port.write(data)
            self._port.flush()
        except Exception as err:  # SerialException, SerialTimeoutException, OSError
            raise LinkError(f"{self.name}: write failed: {err}") from err
        if n is not None and n != len(data):
            raise LinkError(f"{self.name}: wrote {n} of {len(data)} bytes")
        self.bytes_written += len(data)

    def _read(self, n: int, deadline: float) -> bytes:
        """Up to ``n`` bytes, waiting until ``deadline`` (``time.monotonic()``)."""
        out = bytearray()
        port = self._port
        while len(out) < n:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            try:
                port.timeout = min(left, self.timeout)
                chunk = port.read(n - len(out))
            except Exception as err:
                raise LinkError(f"{self.name}: read failed: {err}") from err
            out += chunk
        return bytes(out)

    def _check_hangup(self) -> None:
        """Read (and drop) what input is pending before a write: nothing is expected then, and
        reading is how a port closed by the other end shows up. A TCP socket takes the first
        write after the peer closed without error, so without this check a stop could be
        counted as sent when it reached nobody."""
        n = self._pending()
        if n <= 0:
            return
        try:
            self._port.read(n)
        except Exception as err:  # SerialException("socket disconnected"), OSError
            raise LinkError(f"{self.name}: the port was closed: {err}") from err

    def _discard_input(self) -> None:
        try:
            self._port.reset_input_buffer()
        except Exception as err:
            raise LinkError(f"{self.name}: cannot reset the input buffer: {err}") from err

    def _pending(self) -> int:
        try:
            return int(self._port.in_waiting)
        except Exception:  # noqa: BLE001 - not every port type knows
            return 0

    def _retrying(self, error: LinkError) -> None:
        """Count a failed attempt that is about to be retried and report it."""
        self.retries_done += 1
        if self.on_retry is not None:
            try:
                self.on_retry(f"retrying after: {error}")
            except Exception:  # noqa: BLE001 - reporting must not break the link
                pass

    def send(self, data: bytes) -> None:
        """Write raw protocol bytes (a command without reply)."""
        with self._lock:
            self._write(bytes(data))

    def query(self, command: int, n_reply: int, data: bytes = b"", *,
              check: Callable[[bytes], str | None] | None = None, deadline: float | None = None) -> bytes:
        """Send ``command`` (+ ``data``) and return its ``n_reply``-byte reply.

        Stale input is discarded first; a short reply is :class:`LinkTimeout`, a
        reply followed by unexpected extra bytes, or one that ``check(reply)`` calls
        implausible (it returns why, or None), is retried (``retries`` times).
        ``deadline`` (``time.monotonic()``) bounds all attempts together: none starts after
        it, each waits at most until it; if it has already passed, one attempt of ``timeout``
        is still made (a stalled caller must not condemn a healthy robot).
        """
        with self._lock:
            last: LinkError | None = None
            for attempt in range(self.retries + 1):
                now = time.monotonic()
                if attempt and deadline is not None and now >= deadline:
                    break
                if last is not None:
                    self._retrying(last)
                wait = self.timeout if deadline is None or deadline <= now and not attempt \
                    else min(self.timeout, deadline - now)
                self._discard_input()
                self._write(bytes((command,)) + bytes(data))
                reply = self._read(n_reply, time.monotonic() + wait)
                if len(reply) < n_reply:
                    last = LinkTimeout(
                        f"{self.name}: command 0x{command:02X}: {len(reply)} of {n_reply} reply bytes "
                        f"within {wait:.3g} s"
                    )
                    continue
                time.sleep(min(0.002, self.timeout))  # anything after the reply means it was garbled
                if self._pending():
                    last = LinkError(f"{self.name}: command 0x{command:02X}: extra bytes after the reply")
                    continue
                why = check(reply) if check is not None else None
                if why is not None:
                    last = LinkError(f"{self.name}: command 0x{command:02X}: {why}")
                    continue
                self.last_reply = time.monotonic()
                return reply
            assert last is not None
            raise last

    # --- commands -----------------------------------------------------------------------
    def handshake(self) -> str:
        """Send 0x81 (it also stops the motors) and check the signature; returns it.

        Garbage before the signature is skipped; each attempt reads until
        a valid signature appears or the timeout passes.
        """
        with self._lock:
            seen = bytearray()
            for attempt in range(self.retries + 1):
                if attempt:
                    self._retrying(LinkError(f"{self.name}: no 3pi signature in reply {bytes(seen)!r}")
                                   if seen else LinkTimeout(f"{self.name}: no reply to 0x81 within {self.timeout} s"))
                self._discard_input()
                self._write(bytes((SIGNATURE,)))
                deadline = time.monotonic() + self.timeout
                seen = bytearray()
                while time.monotonic() < deadline:
                    seen += self._read(1, deadline)
                    for sig in SIGNATURES:
                        if seen.endswith(sig):
                            self.signature = sig.decode("ascii")
                            self.last_reply = time.monotonic()
                            return self.signature
                    if len(seen) > 64:
                        break
            if seen:
                raise LinkError(f"{self.name}: no 3pi signature in reply {bytes(seen)!r}")
            raise LinkTimeout(f"{self.name}: no reply to the signature command 0x81 within {self.timeout} s")

    def motors(self, left: int, right: int) -> None:
        """Set both motors: signed speed bytes ``-127..127`` (0xC1/0xC2 left, 0xC5/0xC6 right)."""
        data = motor_bytes(left, right)
        with self._lock:
            self._write(data)

    def stop(self) -> None:
        """Both motors to 0 (``C1 00 C5 00``); counted in ``stops_sent``."""
        with self._lock:
            self._write(STOP_BYTES)
            self.stops_sent += 1

    def battery_mv(self, deadline: float | None = None) -> int:
        """Battery voltage (mV), command 0xB1, u16 little-endian; a reading outside
        :data:`BATTERY_PLAUSIBLE_MV` is junk and retried, then :class:`LinkError`.
        ``deadline`` as in :meth:`query`. Also the bridge's liveness query (2 reply bytes)."""
        reply = self.query(BATTERY, 2, check=_battery_check, deadline=deadline)
        return int.from_bytes(reply, "little")

    def confirm_stop(self) -> bool:
        """Stop the motors with 0x81 (the signature command also stops them) and wait for its
        reply: True if the robot answered, so it parsed the stop. One attempt of ``timeout``."""
        with self._lock:
            retries, self.retries = self.retries, 0
            try:
                self.handshake()
            except LinkError:
                return False
            finally:
                self.retries = retries
            return True

    def trimpot(self) -> int:
        """Trimpot position 0–1023 (command 0xB0); a reply above 1023 is junk and retried."""
        reply = self.query(TRIMPOT, 2, check=lambda r: None if int.from_bytes(r, "little") <= 1023
                           else f"implausible trimpot {int.from_bytes(r, 'little')} (0–1023)")
        return int.from_bytes(reply, "little")

    def round_trip(self) -> float:
        """Seconds for one signature exchange (the radio's latency)."""
        start = time.monotonic()
        self.handshake()
        return time.monotonic() - start

    def print_lcd(self, text: str) -> None:
        """Clear the LCD and print up to 8 ASCII characters."""
        raw = text.encode("ascii", "replace")[:8]
        raw = bytes(b & 0x7F for b in raw)
        with self._lock:
            self._write(bytes((CLEAR_LCD,)) + (bytes((PRINT, len(raw))) + raw if raw else b""))

    def __repr__(self) -> str:
        return f"Link({self.url!r}, name={self.name!r})"
