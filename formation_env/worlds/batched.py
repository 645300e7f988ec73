"""The kinematic world of many envs at once: robots as exact unicycles in numpy arrays.

The batched twin of :class:`formation_env.worlds.KinematicWorld`: poses are arrays
``x, y, theta`` of shape ``(num_envs, n)`` (m, rad), leader first along the robot axis,
and each robot moves on the exact arc of :func:`formation_env.geometry.unicycle_arcs`
over the control period. Bodies do not interact; the env detects contacts.
"""

from __future__ import annotations

import numpy as np

from formation_env.geometry import unicycle_arcs


class BatchedKinematicWorld:
    """``num_envs`` kinematic worlds of ``n`` robots each, control period ``dt`` (s)."""

    def __init__(self, num_envs: int, n: int, dt: float) -> None:
        self.num_envs, self.n, self.dt = num_envs, n, dt
        self.x = np.zeros((num_envs, n))
        self.y = np.zeros((num_envs, n))
        self.theta = np.zeros((num_envs, n))

    def reset(self, envs: np.ndarray, poses: np.ndarray) -> None:
        """Place the robots of the envs ``envs`` (indices) at ``poses[len(envs), n, 3]`` (m, rad)."""
        self.x[envs], self.y[envs], self.theta[envs] = poses[..., 0], poses[..., 1], poses[..., 2]

    def step(self, v: np.ndarray, omega: np.ndarray) -> None:
        """Move every robot for one period at body velocities ``v, ω[num_envs, n]`` (m/s, rad/s)."""
        self.x, self.y, self.theta = unicycle_arcs(self.x, self.y, self.theta, v, omega, self.dt)

    def poses(self) -> np.ndarray:
        """``(num_envs, n, 3)`` poses ``(x, y, θ)`` (m, rad)."""
        return np.stack((self.x, self.y, self.theta), axis=-1)
