"""Robot parameters and the differential-drive model.

Defaults describe a Pololu 3pi (see the package README). Values marked
*estimate* have no primary source: calibrate them for real robots.

The drive model turns a commanded ``(v, ω)`` (m/s, rad/s) into the body velocity
the robot really has, once per control step:

1. wheel speeds ``v_R = v + ω L/2``, ``v_L = v − ω L/2`` (m/s);
2. saturation of both wheels by **one common factor** so ``|v_R|, |v_L| ≤ wheel_speed_max``
   (keeps the curvature of the path, ``docs/navigation-function.md`` §6);
3. dead band (static friction): a wheel commanded below ``dead_band`` does not turn;
4. first-order motor lag with time constant ``motor_lag`` (exact discretisation
   for a zero-order hold over the control period);
5. back to ``v = (v_R + v_L)/2``, ``ω = (v_R − v_L)/L``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from formation_env.validation import number

#: largest value (and its unit) each :class:`RobotParams` field may take: far beyond any wheeled
#: robot, yet small enough that every product the env forms (speeds times periods, squared
#: commands in the reward, float32 observations) stays finite
PHYSICAL_MAXIMA: dict[str, tuple[float, str]] = {
    "body_radius": (10.0, " m"),
    "d": (10.0, " m"),
    "wheel_base": (10.0, " m"),
    "wheel_radius": (10.0, " m"),
    "wheel_speed_max": (100.0, " m/s"),
    "v_max": (100.0, " m/s"),
    "omega_max": (1000.0, " rad/s"),
    "mass": (1e4, " kg"),
    "traction_force": (1e6, " N"),
    "motor_lag": (100.0, " s"),
    "dead_band": (100.0, " m/s"),
}


@dataclass(frozen=True)
class RobotParams:
    """Physical parameters of one differential-drive robot (SI units).

    Attributes:
        body_radius: radius ``h`` of the body disc (m). 3pi: 0.0475.
        d: offset of the output point ahead of the axle centre (m). The paper: 0.04.
        wheel_base: distance ``L`` between the wheels (m). 3pi: 0.08 (*estimate*).
        wheel_radius: wheel radius (m). 3pi: 0.017.
        wheel_speed_max: top speed of each wheel's rim (m/s). 0.5 is half the 3pi's top speed.
        v_max: limit of the commanded forward speed (m/s); bounds the action space.
        omega_max: limit of the commanded turn rate (rad/s); bounds the action space.
        mass: mass (kg). 3pi with four AAA cells: about 0.13 (*estimate*).
        traction_force: largest force the wheels' grip can exert on the floor (N),
            about ``μ m g`` with ``μ ≈ 0.6`` (*estimate*). Bounds pushes in the physics.
        motor_lag: time constant of the wheels' first-order lag (s) (*estimate*); 0 = none.
        dead_band: wheel speed below which a commanded wheel does not move (m/s),
            from static friction (*estimate*); 0 = none.

    Every field must be finite, positive (``motor_lag`` and ``dead_band`` may be 0) and at
    most its :data:`PHYSICAL_MAXIMA` entry; otherwise ``ValueError`` names the field.
    """

    body_radius: float = 0.0475
    d: float = 0.04
    wheel_base: float = 0.08
    wheel_radius: float = 0.017
    wheel_speed_max: float = 0.5
    v_max: float = 0.5
    omega_max: float = 6.0
    mass: float = 0.13
    traction_force: float = 0.8
    motor_lag: float = 0.05
    dead_band: float = 0.01

    def __post_init__(self) -> None:
        for f in fields(self):
            may_be_zero = f.name in ("motor_lag", "dead_band")
            upper, unit = PHYSICAL_MAXIMA[f.name]
            value = number(
                f"RobotParams.{f.name}", getattr(self, f.name), positive=not may_be_zero,
                minimum=0.0 if may_be_zero else None, maximum=upper, unit=unit,
            )
            object.__setattr__(self, f.name, value)
        if self.dead_band >= self.wheel_speed_max:
            raise ValueError(
                f"RobotParams.dead_band ({self.dead_band}) must be below wheel_speed_max "
                f"({self.wheel_speed_max}), or the robot cannot move"
            )

    @classmethod
    def ideal(cls, **overrides: float) -> RobotParams:
        """A 3pi-sized robot with no motor lag and no dead band: the paper's unicycle."""
        return cls(**{"motor_lag": 0.0, "dead_band": 0.0, **overrides})

    def replace(self, **changes: float) -> RobotParams:
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)

    def as_dict(self) -> dict[str, float]:
        return asdict(self)

    @property
    def traction_torque(self) -> float:
        """Largest yaw torque the wheels can exert (N·m): traction at half the wheel base."""
        return self.traction_force * 0.5 * self.wheel_base


def wheel_speeds(v: float, omega: float, wheel_base: float) -> tuple[float, float]:
    """``(v_R, v_L)`` (m/s) for a body velocity ``(v, ω)``."""
    half = 0.5 * omega * wheel_base
    return v + half, v - half


def body_velocity(v_right: float, v_left: float, wheel_base: float) -> tuple[float, float]:
    """``(v, ω)`` for wheel rim speeds ``(v_R, v_L)`` (m/s)."""
    return 0.5 * (v_right + v_left), (v_right - v_left) / wheel_base


def saturate_common(a: float, b: float, limit: float) -> tuple[float, float, float]:
    """Scale ``(a, b)`` by one factor so that ``|a|, |b| ≤ limit``; returns ``(a', b', factor)``.

    ``factor`` is 1 when nothing saturates, else in ``(0, 1)``.
    """
    peak = max(abs(a), abs(b))
    if peak <= limit:
        return a, b, 1.0
    factor = limit / peak
    return a * factor, b * factor, factor


class DriveModel:
    """The wheels of ``n`` robots: saturation, dead band and lag (see the module docstring).

    State: the wheels' actual rim speeds. :meth:`step` advances them by one
    control period and returns the body velocities the world should integrate.
    It is the env's hot path, so it fuses :func:`wheel_speeds`,
    :func:`saturate_common` and :func:`body_velocity` into one loop; a property
    test holds it equal to them.
    """

    __slots__ = ("robot", "dt", "alpha", "n", "right", "left", "saturated")

    def __init__(self, robot: RobotParams, n: int, dt: float) -> None:
        self.robot = robot
        self.dt = dt
        self.n = n
        self.alpha = 1.0 if robot.motor_lag == 0.0 else -math.expm1(-dt / robot.motor_lag)
        self.reset()

    def reset(self) -> None:
        """Wheels at rest."""
        self.right = [0.0] * self.n
        self.left = [0.0] * self.n
        self.saturated = [False] * self.n

    def step(self, v: Sequence[float], omega: Sequence[float]) -> tuple[list[float], list[float]]:
        """Advance every robot's wheels under commands ``(v_i, ω_i)`` (m/s, rad/s); return the
        body velocities ``([v_i], [ω_i])`` they produce."""
        robot = self.robot
        base = robot.wheel_base
        half_base = 0.5 * base
        limit = robot.wheel_speed_max
        band = robot.dead_band
        alpha = self.alpha
        right_now, left_now, saturated = self.right, self.left, self.saturated
        v_out = [0.0] * self.n
        w_out = [0.0] * self.n
        for i in range(self.n):
            turn = omega[i] * half_base
            right = v[i] + turn  # wheel_speeds
            left = v[i] - turn
            peak = right if right > -right else -right  # saturate_common
            if left > peak or -left > peak:
                peak = left if left > -left else -left
            if peak > limit:
                factor = limit / peak
                right *= factor
                left *= factor
                saturated[i] = True
            else:
                saturated[i] = False
            if -band < right < band:  # dead band
                right = 0.0
            if -band < left < band:
                left = 0.0
            r = right_now[i]  # first-order lag
            r += alpha * (right - r)
            l = left_now[i]
            l += alpha * (left - l)
            right_now[i] = r
            left_now[i] = l
            v_out[i] = 0.5 * (r + l)  # body_velocity
            w_out[i] = (r - l) / base
        return v_out, w_out


# --- batched forms: numpy arrays of any shape, one formula each (the twins of DriveModel.step) ---


def wheel_speeds_array(v: np.ndarray, omega: np.ndarray, wheel_base: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`wheel_speeds` of every entry: ``v_R = v + ω L/2``, ``v_L = v − ω L/2`` (m/s)."""
    half = omega * (0.5 * wheel_base)
    return v + half, v - half


def saturate_common_array(
    a: np.ndarray, b: np.ndarray, limit: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`saturate_common` of every entry: ``(a', b', saturated)`` with both scaled by
    ``limit / max(|a|, |b|)`` where that peak exceeds ``limit`` (the path's curvature kept)."""
    peak = np.maximum(np.abs(a), np.abs(b))
    saturated = peak > limit
    factor = np.where(saturated, limit / np.where(saturated, peak, 1.0), 1.0)
    return np.where(saturated, a * factor, a), np.where(saturated, b * factor, b), saturated


def dead_band_array(wheel: np.ndarray, band: float) -> np.ndarray:
    """Wheel rim speeds (m/s) with those commanded inside ``(−band, band)`` set to 0 (static friction)."""
    return np.where((wheel > -band) & (wheel < band), 0.0, wheel)


def motor_lag_array(actual: np.ndarray, commanded: np.ndarray, alpha: float) -> np.ndarray:
    """One control period of the first-order lag: ``x ← x + α (u − x)``, ``α = 1 − e^{−dt/τ}``."""
    return actual + alpha * (commanded - actual)


def body_velocity_array(v_right: np.ndarray, v_left: np.ndarray, wheel_base: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`body_velocity` of every entry: ``v = (v_R + v_L)/2``, ``ω = (v_R − v_L)/L``."""
    return 0.5 * (v_right + v_left), (v_right - v_left) / wheel_base


def lag_factor(robot: RobotParams, dt: float) -> float:
    """``α = 1 − e^{−dt/τ}`` of the motor lag over a control period ``dt`` (s); 1 without lag."""
    return 1.0 if robot.motor_lag == 0.0 else -math.expm1(-dt / robot.motor_lag)


def drive_step_array(
    robot: RobotParams,
    alpha: float,
    right: np.ndarray,
    left: np.ndarray,
    v: np.ndarray,
    omega: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:meth:`DriveModel.step` on arrays: wheels ``right, left`` (m/s, actual rim speeds) under
    commands ``(v, ω)`` (m/s, rad/s), all of one shape. Returns the new ``(right, left)``, the
    body velocity ``(v, ω)`` they produce and the saturation flags (steps 1–5 of the module
    docstring; the formulas of the ``*_array`` functions above, fused: each step writes into
    the arrays of the one before, and a saturation or dead band that acts nowhere costs one test)."""
    cmd_right, cmd_left = wheel_speeds_array(v, omega, robot.wheel_base)  # 1. wheel speeds
    limit = robot.wheel_speed_max
    peak = np.maximum(np.abs(cmd_right), np.abs(cmd_left))
    saturated = peak > limit
    if saturated.any():  # 2. one common factor limit / peak where the peak exceeds the limit
        factor = np.divide(limit, peak, out=peak, where=saturated)
        np.multiply(cmd_right, factor, out=cmd_right, where=saturated)
        np.multiply(cmd_left, factor, out=cmd_left, where=saturated)
    band = robot.dead_band
    if band > 0.0:  # 3. a wheel commanded inside (−band, band) does not turn
        for wheel in (cmd_right, cmd_left):
            np.copyto(wheel, 0.0, where=np.abs(wheel) < band)
    cmd_right -= right  # 4. x ← x + α (u − x)
    cmd_right *= alpha
    cmd_right += right
    cmd_left -= left
    cmd_left *= alpha
    cmd_left += left
    v_body, w_body = body_velocity_array(cmd_right, cmd_left, robot.wheel_base)  # 5. body velocity
    return cmd_right, cmd_left, v_body, w_body, saturated
