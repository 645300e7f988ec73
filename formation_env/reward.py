"""Formation errors and the LFS-style reward (from true poses, never from noisy ones).

Errors of follower ``k`` (metres):

* **local** — distance of its output point from the point its parents' *actual*
  poses ask for: one parent carries the desired offset in its own frame
  (chart (3)); two parents carry the desired triangle on their actual base
  (chart (6)). This is what the follower's own controller can correct.
* **global** — distance from the leader-anchored formation ``c0 + R(θ0) p_des``.
* **chart** — ``(l̃, ψ̃) = (l − l_des, wrap(ψ − ψ_des))`` in the chart of §2
  (one parent) or of ``(l21, ψ21)`` (two parents); metres and radians.

Reward of follower ``k`` for one control step of ``dt`` seconds::

    r_k = −[ (e_k / error_scale)² + effort_weight ((v/v_max)² + (ω/ω_max)²) ] · dt
          − collision_penalty · [follower k touches another robot]

Relation to Leader-to-Formation Stability. LFS asks
``‖x̃(t)‖ ≤ β(‖x̃(0)‖, t) + γ sup_τ ‖u0(τ)‖``: the formation error decays from
its start (the ``β`` term) and then stays within a gain ``γ`` of the leader's
input. The return is minus the integral of ``(e/error_scale)²``, an L2 measure
of the same error signal: a policy that maximises it shrinks both the
transient and the asymptotic floor ``γ sup ‖u0‖`` for the leader programs it is
trained on. The effort term keeps commands small where error is already small;
the collision penalty stands for the safety the navigation functions guarantee.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

from formation_env.barriers import OneParentGeometry
from formation_env.formation import FormationSpec
from formation_env.robot import RobotParams


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the reward (see the module docstring)."""

    error_scale: float = 0.1  #: m; an error of this size costs 1 per second
    effort_weight: float = 0.01  #: cost per second of full-scale commands
    collision_penalty: float = 10.0  #: one-off cost of a step in contact

    def __post_init__(self) -> None:
        for name in ("error_scale", "effort_weight", "collision_penalty"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
            if value < 0 or (name == "error_scale" and value == 0):
                raise ValueError(f"{name} must be {'> 0' if name == 'error_scale' else '≥ 0'}, got {value!r}")


class Errors(NamedTuple):
    """Errors of every follower at one instant (lists indexed by follower ``k − 1``)."""

    local: list[float]
    global_: list[float]
    chart: list[tuple[float, float]]
    desired: list[tuple[float, float]]  #: leader-anchored desired output points (world, m)


class FormationErrors:
    """Computes :class:`Errors` from reference points and headings of all robots."""

    def __init__(self, formation: FormationSpec, robot: RobotParams) -> None:
        self.n = formation.n_robots
        # one entry per follower: (k, parents, offsets, goal, chart target (l_des, ψ_des))
        self._plan = [
            (
                k,
                formation.parents(k),
                formation.desired_offsets(k),
                formation.followers[k - 1].desired,
                (g.l_des, g.psi_des) if isinstance(g, OneParentGeometry) else (g.l21des, g.psi21des),
            )
            for k, g in enumerate(formation.chart_geometry(robot), start=1)
        ]

    def compute(
        self,
        rx: Sequence[float],
        ry: Sequence[float],
        theta: Sequence[float],
        c: Sequence[float],
        s: Sequence[float],
    ) -> Errors:
        """Errors from reference points ``r`` (m), headings and their cosines/sines.

        This runs every env step, so the geometry is written out inline: the
        local goal is :func:`~formation_env.geometry.desired_one_parent` or
        :func:`~formation_env.geometry.desired_two_parents`, the chart
        :func:`~formation_env.geometry.chart_one_parent` or
        :func:`~formation_env.geometry.chart_two_parents`, the global goal
        :func:`~formation_env.geometry.rotate`; ``tests/test_reward.py`` holds
        this method equal to those functions.
        """
        hypot, atan2, remainder = math.hypot, math.atan2, math.remainder
        pi, two_pi = math.pi, 2.0 * math.pi
        local, global_, chart, desired = [], [], [], []
        c0, s0, x0, y0 = c[0], s[0], rx[0], ry[0]
        for k, parents, offsets, (gx, gy), (l_des, psi_des) in self._plan:
            px, py = rx[k], ry[k]
            if len(parents) == 1:
                j = parents[0]
                (ox, oy), = offsets
                cj, sj, bx, by = c[j], s[j], rx[j], ry[j]
                goal_x, goal_y = bx + cj * ox - sj * oy, by + sj * ox + cj * oy
                base_angle = theta[j]
            else:
                a, b = parents
                (oax, oay), (obx, oby) = offsets
                bx, by = rx[b], ry[b]
                ux, uy = bx - rx[a], by - ry[a]  # actual base r_b − r_a
                wx, wy = oax - obx, oay - oby  # desired base
                norm = hypot(ux, uy) * hypot(wx, wy)
                cr, sr = ((ux * wx + uy * wy) / norm, (wx * uy - wy * ux) / norm) if norm else (1.0, 0.0)
                goal_x, goal_y = bx + cr * obx - sr * oby, by + sr * obx + cr * oby
                base_angle = atan2(uy, ux)
            ex, ey = px - bx, py - by
            local.append(hypot(px - goal_x, py - goal_y))
            psi_err = remainder(atan2(ey, ex) - base_angle - psi_des, two_pi)
            chart.append((hypot(ex, ey) - l_des, pi if psi_err == -pi else psi_err))
            goal_x, goal_y = x0 + c0 * gx - s0 * gy, y0 + s0 * gx + c0 * gy
            global_.append(hypot(px - goal_x, py - goal_y))
            desired.append((goal_x, goal_y))
        return Errors(local, global_, chart, desired)


def separations(
    x: Sequence[float], y: Sequence[float], two_h: float
) -> tuple[list[float], list[bool]]:
    """For every robot: the smallest centre distance to another robot (m), and whether it is
    in contact (centre distance below ``2h``)."""
    n = len(x)
    nearest = [math.inf] * n
    for i in range(n):
        xi, yi = x[i], y[i]
        for j in range(i + 1, n):
            dist = math.hypot(x[j] - xi, y[j] - yi)
            if dist < nearest[i]:
                nearest[i] = dist
            if dist < nearest[j]:
                nearest[j] = dist
    return nearest, [dist < two_h for dist in nearest]


def step_rewards(
    errors: Sequence[float],
    v: Sequence[float],
    omega: Sequence[float],
    collided: Sequence[bool],
    weights: RewardWeights,
    robot: RobotParams,
    dt: float,
) -> list[float]:
    """Rewards of every follower for one control step (see the module docstring)."""
    inv_scale2 = 1.0 / (weights.error_scale * weights.error_scale)
    inv_v2 = 1.0 / (robot.v_max * robot.v_max)
    inv_w2 = 1.0 / (robot.omega_max * robot.omega_max)
    effort = weights.effort_weight
    penalty = weights.collision_penalty
    out = []
    for e, vk, wk, hit in zip(errors, v, omega, collided):
        r = -(e * e * inv_scale2 + effort * (vk * vk * inv_v2 + wk * wk * inv_w2)) * dt
        out.append(r - penalty if hit else r)
    return out
