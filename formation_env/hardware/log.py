"""The run log: every pose frame, command, stop and event as JSON lines, flushed as written.

One JSON object per line, each with ``kind`` and the clock time ``t`` (s):

=========== ==================================================================
kind        fields
=========== ==================================================================
``header``  ``meta``: the run's settings (formation, dt, robots, calibration, …)
``reset``   ``poses``: the poses read at reset; ``requested``: what the env asked for
``command`` ``step``; per robot ``v``, ``omega`` (m/s, rad/s) and ``bytes`` (signed left, right)
``poses``   ``step``, ``t_capture`` (s), ``poses`` (``[x, y, θ]`` or ``null``), ``used`` (the
            poses the env used, after holding lost markers)
``stop``    ``reason``; ``robots``: names sent a stop; ``failed``: those whose stop could not be
            written, with the error per name in ``errors``
``event``   ``what`` and free fields (battery readings, overruns, link retries, …)
``end``     ``summary`` (steps, ``tripped``: the last safety-stop reason, ``unstopped``, …)
=========== ==================================================================

Each line is flushed (and by default ``os.fsync``-ed) before the next one is
written, so a crash or a kill keeps everything up to it; :func:`read_log` skips a
last line cut short by a crash.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from pathlib import Path
from typing import Any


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
        fsync: also ``os.fsync`` every line (survives a power cut, not only a crash).
    """

    def __init__(self, path: str | Path, *, fsync: bool = True) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 - closed in close()
        self._fsync = fsync
        self._lock = threading.Lock()
        self.lines = 0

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
        line = json.dumps(_clean({"kind": kind, "t": t, **fields}), separators=(",", ":"))
        with self._lock:
            if self._file.closed:
                return
            self._file.write(line + "\n")
            self._file.flush()
            if self._fsync:
                os.fsync(self._file.fileno())
            self.lines += 1

    def close(self) -> None:
        with self._lock:
            if not self._file.closed:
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
