"""Exact unicycle kinematics: the model of the paper (eq. (1))."""

from __future__ import annotations

from collections.abc import Sequence

from formation_env.geometry import unicycle_arc


class KinematicWorld:
    """Robots as unicycles integrated exactly over each control period ``dt`` (s).

    Body velocities are held constant over the period (zero-order hold), so each
    robot moves on an exact circular arc. Bodies do not interact.
    """

    def __init__(self, n: int, dt: float) -> None:
        self.n = n
        self.dt = dt
        self.x = [0.0] * n
        self.y = [0.0] * n
        self.theta = [0.0] * n

    def reset(self, poses: Sequence[tuple[float, float, float]]) -> None:
        self.x = [float(p[0]) for p in poses]
        self.y = [float(p[1]) for p in poses]
        self.theta = [float(p[2]) for p in poses]

    def step(self, v: Sequence[float], omega: Sequence[float]) -> None:
        dt = self.dt
        x, y, theta = self.x, self.y, self.theta
        for i in range(self.n):
            x[i], y[i], theta[i] = unicycle_arc(x[i], y[i], theta[i], v[i], omega[i], dt)

    def close(self) -> None:
        pass
