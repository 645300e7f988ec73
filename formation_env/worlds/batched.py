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
    """``num_envs`` kinematic worlds of ``n`` robots each, control period ``dt`` (s).

    The poses live in one ``(num_envs, n, 3)`` array; :attr:`x`, :attr:`y`, :attr:`theta`
    are views of it (one stride each, so that numpy runs every elementwise step as one loop),
    and :meth:`step` writes the new poses in place.
    """

    def __init__(self, num_envs: int, n: int, dt: float) -> None:
        self.num_envs, self.n, self.dt = num_envs, n, dt
        #: the live ``(num_envs, n, 3)`` poses (read them; write through :meth:`reset` and :meth:`step`)
        self.array = np.zeros((num_envs, n, 3))
        self.x, self.y, self.theta = self.array[..., 0], self.array[..., 1], self.array[..., 2]

    def reset(self, envs: np.ndarray, poses: np.ndarray) -> None:
        """Place the robots of the envs ``envs`` (indices) at ``poses[len(envs), n, 3]`` (m, rad)."""
        self.array[envs] = poses

    def step(
        self,
        v: np.ndarray,
        omega: np.ndarray,
        heading: tuple[np.ndarray, np.ndarray] | None = None,
        new_heading: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        """Move every robot for one period at body velocities ``v, ω[num_envs, n]`` (m/s, rad/s).
        ``heading``: ``(cos θ, sin θ)`` of the current poses, if known (the env's last frame):
        :func:`~formation_env.geometry.unicycle_arcs` then needs no trigonometry of ``θ``, and
        writes those of the new poses into ``new_heading`` if given."""
        unicycle_arcs(
            self.x, self.y, self.theta, v, omega, self.dt,
            out=(self.x, self.y, self.theta), heading=heading, new_heading=new_heading,
        )

    def poses(self) -> np.ndarray:
        """``(num_envs, n, 3)`` poses ``(x, y, θ)`` (m, rad), a copy."""
        return self.array.copy()
