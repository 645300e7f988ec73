"""Formation errors and the LFS-style reward (from true poses, never from noisy ones).

The functions here are the reference, written as the math reads on numpy arrays
with any leading batch dimensions (``poses[..., n, 3]``, leader first);
:class:`formation_env.frame.FrameKernel` is their fast scalar twin on the env's hot
path, held equal to them by ``tests/test_frame.py``. Errors of follower ``k`` (m):

* :func:`local_error` — distance of its output point from the point its parents'
  *actual* poses ask for (:func:`local_goal`: chart (3) for one parent, chart (6)
  for two). This is what the follower's own controller can correct.
* :func:`global_error` — distance from the leader-anchored formation ``c0 + R(θ0) p_des``.
* :func:`chart_error` — ``(l̃, ψ̃)`` in the chart of ``docs/navigation-function.md`` §2
  (one parent) or of ``(l21, ψ21)`` (two parents); metres and radians.

:func:`reward` is minus their cost per control step. Relation to
Leader-to-Formation Stability: LFS asks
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

import numpy as np

from formation_env.formation import FormationSpec, parent_table
from formation_env.geometry import FrameGeometry, batched, bearing, frame_of, norm, rotated, wrap_angles
from formation_env.robot import RobotParams
from formation_env.validation import number

#: allowed ``error_scale`` (m): from a micrometre (below any measurement) to a kilometre. With the
#: errors an env can produce (< 1e5 m) and ``dt ≤ 1`` s, ``(e / error_scale)² dt < 1e22``: finite
ERROR_SCALE_RANGE = (1e-6, 1e3)
#: largest ``effort_weight`` and ``collision_penalty``: the effort term is at most ``2 w dt`` (the
#: commands are clipped to the action box), so every reward stays finite
MAX_WEIGHT = 1e9


@dataclass(frozen=True)
class RewardWeights:
    """Weights of :func:`reward`; ``ValueError`` outside
    :data:`ERROR_SCALE_RANGE` and ``[0, MAX_WEIGHT]``."""

    error_scale: float = 0.1  #: m; an error of this size costs 1 per second
    effort_weight: float = 0.01  #: cost per second of full-scale commands
    collision_penalty: float = 10.0  #: one-off cost of a step in contact

    def __post_init__(self) -> None:
        lo, hi = ERROR_SCALE_RANGE
        number("error_scale", self.error_scale, minimum=lo, maximum=hi, unit=" m")
        number("effort_weight", self.effort_weight, minimum=0.0, maximum=MAX_WEIGHT)
        number("collision_penalty", self.collision_penalty, minimum=0.0, maximum=MAX_WEIGHT)


def separations(x: Sequence[float], y: Sequence[float], two_h: float) -> tuple[list[float], bool]:
    """For every robot the smallest centre distance to another robot (m), and whether any
    two robots are in contact (centre distance below ``2h``)."""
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
    return nearest, min(nearest) < two_h


# --- the reference: errors, separations and the reward on batched arrays ---------------


def _robot_poses(poses: np.ndarray | FrameGeometry) -> np.ndarray:
    """``poses[..., n, 3]`` of any number ``n ≥ 1`` of robots, checked (:func:`geometry.batched`),
    or the poses of a :class:`~formation_env.geometry.FrameGeometry`."""
    if isinstance(poses, FrameGeometry):
        return poses.poses
    n = np.shape(poses)[-2] if np.ndim(poses) >= 2 else 1
    return batched("poses", poses, max(n, 1), 3)


def _base_turn(formation: FormationSpec, g: FrameGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Per follower, ``(cos, sin)`` of the angle that carries the leader frame onto its parents'
    actual frame: the parent's heading ``θ_j`` for one parent (§2), for two the turn of the
    desired base ``o_a − o_b`` onto the actual one ``r_b − r_a`` (§3; none if the parents coincide)."""
    table = parent_table(formation)
    a, b = table.parents[:, 0], table.parents[:, 1]
    two = table.mask[:, 1]
    actual_base = g.points[..., b[two], :] - g.points[..., a[two], :]
    desired_base = table.offsets[two, 0] - table.offsets[two, 1]
    turn = np.where(norm(actual_base) > 0.0, bearing(actual_base) - bearing(desired_base), 0.0)
    c, s = g.cos[..., a].copy(), g.sin[..., a].copy()  # one parent: cos θ_j, sin θ_j
    c[..., two], s[..., two] = np.cos(turn), np.sin(turn)
    return c, s


def local_goal(formation: FormationSpec, poses: np.ndarray | FrameGeometry, d: float) -> np.ndarray:
    """Desired output point ``[..., n − 1, 2]`` (m, world) of every follower from its parents'
    actual poses (or their :class:`~formation_env.geometry.FrameGeometry`): the desired offset
    from its last parent ``b``, turned onto the parents' frame and attached at ``r_b`` (goals of
    charts (3) and (6); ``geometry.desired_one_parent``, ``geometry.desired_two_parents``)."""
    g = frame_of("poses", poses, formation.n_robots, d)
    table = parent_table(formation)
    c, s = _base_turn(formation, g)
    offset_b = np.where(table.mask[:, 1, None], table.offsets[:, 1], table.offsets[:, 0])  # o_b, or o
    return g.points[..., table.parents[:, 1], :] + rotated(offset_b, c, s)


def local_error(formation: FormationSpec, poses: np.ndarray | FrameGeometry, d: float) -> np.ndarray:
    """``e_k = |p_k − local goal|`` (m) of every follower: ``[..., n − 1]``."""
    g = frame_of("poses", poses, formation.n_robots, d)
    return norm(g.points[..., 1:, :] - local_goal(formation, g, d))


def global_goal(formation: FormationSpec, poses: np.ndarray | FrameGeometry) -> np.ndarray:
    """The leader-anchored formation ``c0 + R(θ0) p_des`` (m, world): ``[..., n − 1, 2]``."""
    g = frame_of("poses", poses, formation.n_robots, None)
    table = parent_table(formation)
    c0, s0 = g.cos[..., 0, None], g.sin[..., 0, None]
    return g.poses[..., 0, None, :2] + rotated(table.desired, c0, s0)


def global_error(formation: FormationSpec, poses: np.ndarray | FrameGeometry, d: float) -> np.ndarray:
    """``|p_k − (c0 + R(θ0) p_des)|`` (m) of every follower: ``[..., n − 1]``."""
    g = frame_of("poses", poses, formation.n_robots, d)
    return norm(g.points[..., 1:, :] - global_goal(formation, g))


def chart_error(formation: FormationSpec, poses: np.ndarray | FrameGeometry, d: float) -> np.ndarray:
    """``(l − l_des, wrap(ψ − ψ_des))`` (m, rad) of every follower: ``[..., n − 1, 2]``.

    One parent, eq. (3): ``l = |p − r|``, ``ψ = arg(p − r) − θ_r``. Two parents, eq. (6):
    ``l21 = |p − r_b|``, ``ψ21 = arg(p − r_b) − arg(r_b − r_a)``; wrap into ``(−π, π]`` (§5).
    """
    g = frame_of("poses", poses, formation.n_robots, d)
    table = parent_table(formation)
    a, b = table.parents[:, 0], table.parents[:, 1]
    points = g.points
    from_b = points[..., 1:, :] - points[..., b, :]
    base = np.where(table.mask[:, 1], bearing(points[..., b, :] - points[..., a, :]), g.poses[..., a, 2])
    l_des, psi_des = table.chart_goals[:, 0], table.chart_goals[:, 1]
    out = np.empty(from_b.shape)
    np.subtract(norm(from_b), l_des, out=out[..., 0])
    out[..., 1] = wrap_angles(bearing(from_b) - base - psi_des)
    return out


def _pairs(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``n (n − 1) / 2`` pairs ``i < j`` of ``n`` robots as index arrays ``(i, j)``, and per
    robot the pairs it is in, ``[n, n − 1]`` (cached per ``n``)."""
    if n not in _PAIRS:
        i, j = np.triu_indices(n, 1)
        incident = np.array([[q for q in range(len(i)) if r in (i[q], j[q])] for r in range(n)], dtype=np.intp)
        _PAIRS[n] = (i, j, incident.reshape(n, n - 1))
    return _PAIRS[n]


_PAIRS: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def nearest_distances(poses: np.ndarray | FrameGeometry) -> np.ndarray:
    """Every robot's smallest centre distance to another robot (m): ``[..., n]`` (``inf`` for a
    lone robot). Each of the ``n (n − 1) / 2`` pairs is measured once."""
    poses = _robot_poses(poses)
    n = poses.shape[-2]
    if n == 1:
        return np.full(poses.shape[:-1], np.inf)
    i, j, incident = _pairs(n)
    gaps = norm(poses[..., j, :2] - poses[..., i, :2])  # |c_j − c_i| per pair
    return gaps[..., incident].min(axis=-1)


def in_contact(poses: np.ndarray | FrameGeometry, robot: RobotParams) -> np.ndarray:
    """Whether any two robots touch (centre distance below ``2h``): ``[...]`` bool."""
    return nearest_distances(poses).min(axis=-1) < 2.0 * robot.body_radius


def outside(poses: np.ndarray | FrameGeometry, arena: float | None) -> np.ndarray:
    """Whether any robot's centre is outside the square ``[−arena, arena]²`` (m): ``[...]`` bool."""
    poses = _robot_poses(poses)
    if arena is None:
        return np.zeros(poses.shape[:-2], dtype=bool)
    return (np.abs(poses[..., :2]) > arena).any(axis=(-2, -1))


def reward(
    formation: FormationSpec,
    poses: np.ndarray | FrameGeometry,
    action: np.ndarray,
    robot: RobotParams,
    weights: RewardWeights,
    dt: float,
    *,
    errors: np.ndarray | None = None,
    nearest: np.ndarray | None = None,
) -> np.ndarray:
    """Reward ``[..., n − 1]`` of every follower for one control step of ``dt`` seconds.

    ``poses[..., n, 3]`` are the true poses after the step (or their
    :class:`~formation_env.geometry.FrameGeometry`), ``action[..., n, 2]`` the commands
    ``(v, ω)`` of the step, both leader first::

        r_k = −[ (e_k / error_scale)² + effort_weight ((v_k/v_max)² + (ω_k/ω_max)²) ] · dt
              − collision_penalty · [follower k touches another robot]

    A caller that has already computed ``local_error(formation, poses, robot.d)`` and
    ``nearest_distances(poses)`` passes them as ``errors`` and ``nearest``.
    """
    g = frame_of("poses", poses, formation.n_robots, robot.d)
    action = batched("action", action, formation.n_robots, 2)
    e = local_error(formation, g, robot.d) if errors is None else errors
    v, w = action[..., 1:, 0], action[..., 1:, 1]
    effort = (v / robot.v_max) ** 2 + (w / robot.omega_max) ** 2
    cost = ((e / weights.error_scale) ** 2 + weights.effort_weight * effort) * dt
    nearest = nearest_distances(g) if nearest is None else nearest
    touching = nearest[..., 1:] < 2.0 * robot.body_radius
    return -cost - weights.collision_penalty * touching
