"""The run log: every pose frame, command, stop and event as JSON lines, flushed as written.

One JSON object per line, each with ``kind``, the run clock's time ``t`` (s) and the
wall-clock time ``wall`` (s since the Unix epoch, :func:`time.time`):

=========== ==================================================================
kind        fields
=========== ==================================================================
``header``  ``meta``: the run's settings (formation, dt, robots, calibration, …)
``reset``   ``poses``: the poses read at reset; ``requested``: what the env asked for
``command`` ``step``; per robot ``v``, ``omega`` (m/s, rad/s) and ``bytes`` (signed left, right),
            written *before* the first byte goes out; a write that then fails adds
            ``failed`` (robot: error) and ``reached`` in an ``event`` ``"command failed"``
``poses``   ``step``, ``t_capture`` (s), ``poses`` (``[x, y, θ]`` or ``null``), ``used`` (the
            poses the env used, after holding lost markers)
``stop``    ``reason``; ``robots``: names sent a stop; ``failed``: those whose stop could not be
            written, with the error per name in ``errors``
``event``   ``what`` and free fields (battery readings, overruns, link retries, …)
``end``     ``summary`` (steps, ``tripped``: the last safety-stop reason, ``unstopped``, …)
=========== ==================================================================

Durability without stalling the control loop: each record is written and flushed to
the operating system in the caller's thread (one ``write`` call, no disk wait), so a
crash of the process — an exception, ``SIGKILL`` — loses **nothing** already written;
a background thread ``os.fsync``-s the file every ``fsync_interval`` (0.25 s by
default), so a power cut or kernel crash loses at most the last ``fsync_interval``
of records. :func:`read_log` skips a last line cut short by a power cut.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from pathlib import Path
from typing import Any

from formation_env.validation import number


def _clean(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if hasattr(value, "item") and callable(value.item):  # numpy scalars
        return _clean(value.item())
    if hasattr(value, "tolist"):
        return _clean(value.tolist())
    return value


class RunLog:
    """Append-only JSON-lines log; thread-safe (the watchdog writes its stops too).

    Args:
        path: the file (created with its folder; appended to if it exists).
        fsync: ``os.fsync`` the file from a background thread every ``fsync_interval`` (s)
            and on close; False: never (the OS writes it back when it likes).
        fsync_interval: the bound (s) on what a power cut can lose (see the module docstring).
    """

    def __init__(self, path: str | Path, *, fsync: bool = True, fsync_interval: float = 0.25) -> None:

        self.fsync_interval = number("fsync_interval", fsync_interval, positive=True)
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 - closed in close()
        self._fsync = fsync
        self._lock = threading.Lock()
        self._dirty = False
        self._done = threading.Event()
        self.lines = 0
        self.fsyncs = 0
        self._syncer: threading.Thread | None = None
        if fsync:
            self._syncer = threading.Thread(target=self._sync_loop, name="run-log-fsync", daemon=True)
            self._syncer.start()

    def _sync_loop(self) -> None:
        while not self._done.wait(self.fsync_interval):
            self._sync()

    def _sync(self) -> None:
        with self._lock:
            if self._file.closed or not self._dirty:
                return
            fd = self._file.fileno()
            self._dirty = False
        try:
            os.fsync(fd)  # outside the lock: the control thread keeps writing meanwhile
            self.fsyncs += 1
        except OSError:
            pass  # closed under us, or a file system without fsync: the OS still has the data

    @classmethod
    def in_folder(cls, folder: str | Path = ".", prefix: str = "robots-run", **kwargs: Any) -> RunLog:
        """A new log ``<folder>/<prefix>-YYYYmmdd-HHMMSS[-n].jsonl``."""
        folder = Path(folder)
        stamp = time.strftime("%Y%m%d-%H%M%S")
        path = folder / f"{prefix}-{stamp}.jsonl"
        n = 1
        while path.exists():
            path = folder / f"{prefix}-{stamp}-{n}.jsonl"
            n += 1
        return cls(path, **kwargs)

    def write(self, kind: str, t: float, **fields: Any) -> None:
        """Append one record (``t``: the run clock's time, s; ``wall`` is added) and hand it to
        the OS at once; a closed log ignores it."""
        line = json.dumps(_clean({"kind": kind, "t": t, "wall": time.time(), **fields}), separators=(",", ":"))
        with self._lock:
            if self._file.closed:
                return
            self._file.write(line + "\n")
            self._file.flush()
            self._dirty = True
            self.lines += 1

    def close(self) -> None:
        """Fsync (when enabled) and close; safe to call again."""
        self._done.set()
        with self._lock:
            if self._file.closed:
                return
            if self._fsync:
                try:
                    os.fsync(self._file.fileno())
                    self.fsyncs += 1
                except OSError:
                    pass
            self._file.close()

    @property
    def closed(self) -> bool:
        return self._file.closed

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_log(path: str | Path) -> list[dict]:
    """Every complete record of a log (a last line cut short by a crash is skipped)."""
    records = []
    with open(path, encoding="utf-8") as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a line cut short by a crash: everything before it is intact
    return records
