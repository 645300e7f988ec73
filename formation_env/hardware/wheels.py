"""From body velocity ``(v, ω)`` to the 3pi's motor bytes, with per-robot calibration.

1. wheel rim speeds ``v_R, v_L`` from :func:`formation_env.robot.wheel_speeds`;
2. both scaled by one factor (:func:`formation_env.robot.saturate_common`) so that
   neither exceeds the wheel limit (the lesser of the configured limit and what
   byte 127 gives), which keeps the path's curvature;
3. per wheel, the open-loop byte map fitted from camera measurements::

       byte = 0                              if |v_wheel| < v_stop
       byte = clip(b0 + |v_wheel| / k, 0, 127) otherwise

   with ``k`` the speed per byte step (m/s) and ``b0`` the dead-band offset (bytes);
4. the sign of the byte is the direction, times the wheel's ``direction`` (−1 for a
   motor wired the other way).

A calibration file (JSON or TOML) lists the robots::

    # robots.toml
    [defaults]                 # optional, applies to every robot
    speed_per_byte = 0.0075    # k, m/s per byte step
    b0 = 8.0                   # dead-band offset, bytes
    v_stop = 0.004             # stop zone, m/s

    [[robots]]
    name = "leader"
    port = "/dev/ttyUSB0"      # or "socket://127.0.0.1:7001", a pty path, ...
    marker_id = 0
    wheel_base = 0.083         # m
    wheel_radius = 0.017       # m
    left_direction = 1
    right_direction = -1
    marker_heading_offset = 0.0  # rad, added to the marker's heading

    [[robots]]
    name = "follower_1"
    port = "none"              # no link on purpose: moved by something else (a leader driven by hand)
    ...

The same keys in JSON: ``{"defaults": {...}, "robots": [{...}, ...]}``; optional
top-level ``arena`` (half-width, m), ``battery_min_mv`` and ``camera`` sections are
read by :func:`load_config` too, and a ``[limits]`` table of
:class:`~formation_env.hardware.safety.SafetyLimits` fields (``pose_timeout``,
``arena_margin``, ``link_silence``, …; see :data:`LIMIT_KEYS`). Units: metres, seconds, radians.

Every robot needs a ``port``: its serial URL, or ``"none"`` to declare that the bridge
does not drive it. Every value is checked (type, finite, range); a bad one is a
``ValueError`` naming the robot and the key and saying what is allowed.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from formation_env.hardware.safety import SafetyLimits
from formation_env.robot import RobotParams, saturate_common, wheel_speeds
from formation_env.validation import integer, number

MAX_BYTE = 127


@dataclass(frozen=True)
class WheelCalibration:
    """One robot's drive calibration (SI units; bytes are motor speed bytes 0–127).

    Attributes:
        wheel_base: distance between the wheels' contact points (m).
        wheel_radius: wheel radius (m); informative (the byte map works in rim speed).
        speed_per_byte: ``k``, rim speed per byte step above ``b0`` (m/s). 3pi: ≈ 0.0075 (*estimate*).
        b0: dead-band offset (bytes): the byte at which the wheel starts to turn.
        v_stop: rim speeds below this (m/s) are sent as byte 0.
        wheel_speed_max: configured rim-speed limit (m/s); the effective limit is also
            bounded by what byte 127 gives, ``k (127 − b0)``.
        left_direction, right_direction: +1, or −1 for a motor wired backwards.
        marker_heading_offset: added to the heading measured from the marker (rad).
    """

    wheel_base: float = 0.08
    wheel_radius: float = 0.017
    speed_per_byte: float = 0.0075
    b0: float = 8.0
    v_stop: float = 0.004
    wheel_speed_max: float = 0.5
    left_direction: int = 1
    right_direction: int = 1
    marker_heading_offset: float = 0.0

    def __post_init__(self) -> None:
        for name in ("wheel_base", "wheel_radius", "speed_per_byte", "wheel_speed_max"):
            value = getattr(self, name)
            if not _finite(value) or value <= 0:
                raise ValueError(f"WheelCalibration.{name} must be > 0, got {value!r}")
        for name in ("b0", "v_stop"):
            value = getattr(self, name)
            if not _finite(value) or value < 0:
                raise ValueError(f"WheelCalibration.{name} must be ≥ 0, got {value!r}")
        if self.b0 >= MAX_BYTE:
            raise ValueError(f"WheelCalibration.b0 must be below {MAX_BYTE}, got {self.b0!r}")
        for name in ("left_direction", "right_direction"):
            if isinstance(getattr(self, name), bool) or getattr(self, name) not in (1, -1):
                raise ValueError(f"WheelCalibration.{name} must be 1 or -1, got {getattr(self, name)!r}")
        if not _finite(self.marker_heading_offset):
            raise ValueError(f"marker_heading_offset must be finite, got {self.marker_heading_offset!r}")

    @property
    def wheel_limit(self) -> float:
        """Effective rim-speed limit (m/s): the configured one or byte 127's, whichever is lower."""
        return min(self.wheel_speed_max, self.speed_per_byte * (MAX_BYTE - self.b0))

    def byte_for(self, v_wheel: float) -> int:
        """Unsigned speed byte for rim speed magnitude ``|v_wheel|`` (m/s)."""
        s = abs(v_wheel)
        if s < self.v_stop:
            return 0
        return int(min(MAX_BYTE, max(0, round(self.b0 + s / self.speed_per_byte))))

    def speed_for(self, byte: int) -> float:
        """Rim speed magnitude (m/s) the byte map predicts for an unsigned byte (inverse of :meth:`byte_for`)."""
        return self.speed_per_byte * max(0.0, abs(byte) - self.b0)

    def replace(self, **changes: Any) -> WheelCalibration:
        return replace(self, **changes)


def _finite(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)


@dataclass(frozen=True)
class WheelCommand:
    """Bytes for one robot and what they mean: signed bytes (sign = direction on the wire),
    the rim speeds after saturation (m/s) and the common saturation factor."""

    left: int
    right: int
    v_left: float
    v_right: float
    factor: float

    @property
    def saturated(self) -> bool:
        return self.factor < 1.0


class WheelMapper:
    """``(v, ω)`` (m/s, rad/s) → :class:`WheelCommand` for one calibrated robot."""

    def __init__(self, calibration: WheelCalibration | None = None) -> None:
        self.calibration = calibration or WheelCalibration()

    def command(self, v: float, omega: float) -> WheelCommand:
        cal = self.calibration
        if not (math.isfinite(v) and math.isfinite(omega)):
            raise ValueError(f"body velocity must be finite, got ({v}, {omega})")
        v_right, v_left = wheel_speeds(v, omega, cal.wheel_base)
        v_right, v_left, factor = saturate_common(v_right, v_left, cal.wheel_limit)
        left = _signed(cal.byte_for(v_left), v_left) * cal.left_direction
        right = _signed(cal.byte_for(v_right), v_right) * cal.right_direction
        return WheelCommand(left, right, v_left, v_right, factor)

    def bytes_for(self, v: float, omega: float) -> tuple[int, int]:
        """Signed ``(left, right)`` motor bytes."""
        c = self.command(v, omega)
        return c.left, c.right

    def wheel_speed(self, signed_byte: int, side: str) -> float:
        """Rim speed (m/s, signed) predicted for a signed byte on wheel ``side`` (``"left"``/``"right"``)."""
        direction = self.calibration.left_direction if side == "left" else self.calibration.right_direction
        sign = 1.0 if signed_byte * direction >= 0 else -1.0
        return sign * self.calibration.speed_for(signed_byte)


def _signed(byte: int, speed: float) -> int:
    return -byte if speed < 0 else byte


# --- configuration files --------------------------------------------------------------------
@dataclass(frozen=True)
class RobotConfig:
    """One robot of the fleet: its name, serial URL (None: not driven by the bridge, declared
    ``port = "none"``), marker id and calibration."""

    name: str
    port: str | None = None
    marker_id: int | None = None
    calibration: WheelCalibration = field(default_factory=WheelCalibration)


@dataclass(frozen=True)
class FleetConfig:
    """The robots (leader first) and the site: arena half-width (m), battery floor (mV),
    camera settings (free-form, read by the CLI)."""

    robots: tuple[RobotConfig, ...]
    arena: float | None = None
    battery_min_mv: float = 4200.0
    camera: dict = field(default_factory=dict)
    limits: dict = field(default_factory=dict)  #: SafetyLimits fields of the ``[limits]`` table

    def as_dict(self) -> dict:
        return {
            "arena": self.arena,
            "battery_min_mv": self.battery_min_mv,
            "camera": dict(self.camera),
            **({"limits": dict(self.limits)} if self.limits else {}),
            "robots": [
                {"name": r.name, "port": NO_PORT if r.port is None else r.port,
                 **({} if r.marker_id is None else {"marker_id": r.marker_id}), **asdict(r.calibration)}
                for r in self.robots
            ],
        }


_CAL_KEYS = {f.name for f in fields(WheelCalibration)}
_DIRECTION_KEYS = {"left_direction", "right_direction"}
_TOP_KEYS = {"robots", "defaults", "arena", "battery_min_mv", "camera", "limits"}
#: keys of the optional ``[limits]`` table (:class:`~formation_env.hardware.safety.SafetyLimits`)
LIMIT_KEYS = ("v_max", "omega_max", "pose_timeout", "max_missed_frames", "arena_margin", "battery_every",
              "watchdog_timeout", "link_silence", "liveness_interval")
#: the ``port`` of a robot the bridge does not drive (moved by hand or by something else)
NO_PORT = "none"


def _calibration_values(where: str, table: Any) -> dict[str, Any]:
    """The calibration keys of ``table`` checked by type (numbers finite, directions ±1)."""
    if not isinstance(table, dict):
        raise ValueError(f"{where} must be a table of calibration keys, got {table!r}")
    unknown = set(table) - _CAL_KEYS
    if unknown:
        raise ValueError(f"{where}: unknown keys {sorted(unknown)}; known: {sorted(_CAL_KEYS)}")
    out: dict[str, Any] = {}
    for key, value in table.items():
        if key in _DIRECTION_KEYS:
            if isinstance(value, bool) or value not in (1, -1) or not isinstance(value, int):
                raise ValueError(f"{where}: {key} must be 1 or -1, got {value!r}")
            out[key] = value
        else:
            out[key] = number(f"{where}: {key}", value)
    return out


def _robot(i: int, entry: Any, defaults: dict[str, Any]) -> RobotConfig:
    where = f"robots[{i}]"
    if not isinstance(entry, dict):
        raise ValueError(f"{where} must be a table (name, port, marker_id, calibration keys), got {entry!r}")
    entry = dict(entry)
    name = entry.pop("name", "leader" if i == 0 else f"follower_{i}")
    if not isinstance(name, str) or not name.strip():
        raise ValueError(f"{where}: name must be a non-empty string, got {name!r}")
    where = f"robot {name!r}"
    unknown = set(entry) - _CAL_KEYS - {"port", "marker_id"}
    if unknown:
        raise ValueError(f"{where}: unknown keys {sorted(unknown)}; known: port, marker_id, {sorted(_CAL_KEYS)}")
    if "port" not in entry:
        raise ValueError(f"{where} has no 'port': give its serial URL (/dev/ttyUSB0, socket://host:port, …), "
                         f"or port = {NO_PORT!r} for a robot the bridge does not drive")
    port = entry.pop("port")
    if not isinstance(port, str) or not port.strip():
        raise ValueError(f"{where}: port must be a serial URL string or {NO_PORT!r}, got {port!r}")
    marker = entry.pop("marker_id", None)
    if marker is not None:
        integer(f"{where}: marker_id", marker, minimum=0)
    values = {**defaults, **_calibration_values(where, entry)}
    try:
        calibration = WheelCalibration(**values)
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from None
    return RobotConfig(name, None if port.strip().lower() == NO_PORT else port, marker, calibration)


def parse_config(data: Any) -> FleetConfig:
    """A :class:`FleetConfig` from the parsed contents of a JSON or TOML file (see the module
    docstring); ``ValueError`` naming the robot and key for anything not allowed."""
    if not isinstance(data, dict) or not isinstance(data.get("robots"), list) or not data["robots"]:
        raise ValueError("a robot config needs a non-empty list 'robots' of tables ([[robots]] in TOML)")
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise ValueError(f"unknown top-level keys {sorted(unknown)}; known: {sorted(_TOP_KEYS)}")
    defaults = _calibration_values("defaults", data.get("defaults", {}))
    robots = [_robot(i, entry, defaults) for i, entry in enumerate(data["robots"])]
    names = [r.name for r in robots]
    if len(names) != len(set(names)):
        raise ValueError(f"robot names must be distinct, got {names}")
    ids = [r.marker_id for r in robots if r.marker_id is not None]
    if len(ids) != len(set(ids)):
        raise ValueError(f"marker ids must be distinct, got {ids}")
    arena = data.get("arena")
    if arena is not None:
        arena = number("arena (half-width, m)", arena, positive=True)
    battery = number("battery_min_mv", data.get("battery_min_mv", 4200.0), minimum=0.0)
    if battery > 7000:
        raise ValueError(f"battery_min_mv must be ≤ 7000 mV (4 AAA cells never read more), got {battery!r}")
    camera = data.get("camera", {})
    if not isinstance(camera, dict):
        raise ValueError(f"camera must be a table of camera settings, got {camera!r}")
    limits = data.get("limits", {})
    if not isinstance(limits, dict):
        raise ValueError(f"limits must be a table of {list(LIMIT_KEYS)}, got {limits!r}")
    unknown = set(limits) - set(LIMIT_KEYS)
    if unknown:
        raise ValueError(f"limits: unknown keys {sorted(unknown)}; known: {list(LIMIT_KEYS)}")

    try:
        SafetyLimits(arena=arena, battery_min_mv=battery, **limits)
    except ValueError as err:
        raise ValueError(f"limits: {err}") from None
    return FleetConfig(tuple(robots), arena, battery, dict(camera), dict(limits))


def load_config(path: str | Path) -> FleetConfig:
    """Read a fleet config from a ``.json`` or ``.toml`` file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: cannot read the robot config: {err}") from None
    try:
        if path.suffix.lower() == ".toml":
            import tomllib

            data = tomllib.loads(text)
        else:
            data = json.loads(text)
    except ValueError as err:  # tomllib.TOMLDecodeError, json.JSONDecodeError
        raise ValueError(f"{path}: not valid {'TOML' if path.suffix.lower() == '.toml' else 'JSON'}: {err}") \
            from None
    try:
        return parse_config(data)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def save_config(config: FleetConfig, path: str | Path) -> Path:
    """Write a fleet config as JSON (TOML is read-only in the standard library)."""
    path = Path(path)
    path.write_text(json.dumps(config.as_dict(), indent=2) + "\n", encoding="utf-8")
    return path


def ideal_robot(calibration: WheelCalibration, base: RobotParams | None = None) -> RobotParams:
    """The env's drive-stage robot for real hardware: no lag, no dead band (the motors
    supply both), wheel base and wheel limit from the calibration."""
    base = base or RobotParams()
    return base.replace(
        motor_lag=0.0,
        dead_band=0.0,
        wheel_base=calibration.wheel_base,
        wheel_radius=calibration.wheel_radius,
        wheel_speed_max=min(base.wheel_speed_max, calibration.wheel_limit),
    )
