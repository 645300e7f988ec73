"""Formation errors and the LFS-style reward (from true poses, never from noisy ones).

The functions here are the reference, written as the math reads on numpy arrays
with any leading batch dimensions (``poses[..., n, 3]``, leader first, or their
:class:`formation_env.geometry.FrameGeometry`, computed once per frame and shared);
:class:`formation_env.frame.FrameKernel` is their fast scalar twin on the env's hot
path, held equal to them by ``tests/test_frame.py``, :class:`formation_env.vector_env.BatchFrame`
their batched twin in the vector env, held to them by ``tests/test_vector_env.py``. Errors of follower ``k`` (m):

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
from formation_env.geometry import FrameGeometry, batched, frame_of, last_axis_max, last_axis_min, lengths, wrap_angles
from formation_env.observation import check_shape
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
    """Per follower, ``(cos, sin)`` ``[..., n − 1]`` of the angle that carries the leader frame
    onto its parents' actual frame: the parent's heading ``θ_j`` for one parent (§2), for two
    the turn of the desired base ``w = o_a − o_b`` onto the actual one ``u = r_b − r_a`` (§3),
    ``(u·w, w×u) / (|u| |w|)`` as ``geometry.desired_two_parents`` (none if the parents coincide)."""
    table = parent_table(formation)
    a, b = table.parents[:, 0], table.parents[:, 1]
    two = table.mask[:, 1]
    ux, uy = g.rx[..., b[two]] - g.rx[..., a[two]], g.ry[..., b[two]] - g.ry[..., a[two]]  # r_b − r_a
    wx, wy = (table.offsets[two, 0] - table.offsets[two, 1]).T  # o_a − o_b = r_b,des − r_a,des
    norm = lengths(ux, uy) * np.hypot(wx, wy)
    apart = norm != 0.0
    norm[~apart] = 1.0
    c, s = g.cos[..., a], g.sin[..., a]  # one parent: cos θ_j, sin θ_j (gathered: new arrays)
    c[..., two] = np.where(apart, (ux * wx + uy * wy) / norm, 1.0)
    s[..., two] = np.where(apart, (wx * uy - wy * ux) / norm, 0.0)
    return c, s


def _local_goal_xy(formation: FormationSpec, g: FrameGeometry) -> tuple[np.ndarray, np.ndarray]:
    """:func:`local_goal` as its ``x`` and ``y`` components, ``[..., n − 1]`` each (m, world)."""
    table = parent_table(formation)
    c, s = _base_turn(formation, g)
    ox, oy = np.where(table.mask[:, 1, None], table.offsets[:, 1], table.offsets[:, 0]).T  # o_b, or o
    b = table.parents[:, 1]
    return g.rx[..., b] + (c * ox - s * oy), g.ry[..., b] + (s * ox + c * oy)  # r_b + R o_b


def _goal_xy(formation: FormationSpec, g: FrameGeometry, shape: str) -> tuple[np.ndarray, np.ndarray]:
    """The local goal of the ``shape`` mode: the parents' (``"parent"``) or the slot ``g_k``
    (``"leader"``), ``x`` and ``y`` components ``[..., n − 1]`` (m, world)."""
    if check_shape(shape) == "leader":
        return _global_goal_xy(formation, g)
    return _local_goal_xy(formation, g)


def local_goal(
    formation: FormationSpec, poses: np.ndarray | FrameGeometry, d: float, shape: str = "parent"
) -> np.ndarray:
    """Desired output point ``[..., n − 1, 2]`` (m, world) of every follower from its parents'
    actual poses (or their :class:`~formation_env.geometry.FrameGeometry`): the desired offset
    from its last parent ``b``, turned onto the parents' frame and attached at ``r_b`` (goals of
    charts (3) and (6); ``geometry.desired_one_parent``, ``geometry.desired_two_parents``).
    With ``shape="leader"`` it is the follower's slot in the leader's frame,
    ``g_k = c0 + R(θ0) p_des`` (:func:`global_goal`): local and global goals coincide."""
    g = frame_of("poses", poses, formation.n_robots, d)
    return np.stack(_goal_xy(formation, g, shape), axis=-1)


def local_error(
    formation: FormationSpec, poses: np.ndarray | FrameGeometry, d: float, shape: str = "parent"
) -> np.ndarray:
    """``e_k = |p_k − local goal|`` (m) of every follower: ``[..., n − 1]`` (``shape`` as in
    :func:`local_goal`: with ``"leader"`` it is :func:`global_error` by definition)."""
    g = frame_of("poses", poses, formation.n_robots, d)
    gx, gy = _goal_xy(formation, g, shape)
    return lengths(g.rx[..., 1:] - gx, g.ry[..., 1:] - gy)


def _global_goal_xy(formation: FormationSpec, g: FrameGeometry) -> tuple[np.ndarray, np.ndarray]:
    """:func:`global_goal` as its ``x`` and ``y`` components, ``[..., n − 1]`` each (m, world)."""
    px, py = parent_table(formation).desired.T
    c0, s0 = g.cos[..., :1], g.sin[..., :1]
    return g.poses[..., 0, 0, None] + (c0 * px - s0 * py), g.poses[..., 0, 1, None] + (s0 * px + c0 * py)


def global_goal(formation: FormationSpec, poses: np.ndarray | FrameGeometry) -> np.ndarray:
    """The leader-anchored formation ``c0 + R(θ0) p_des`` (m, world): ``[..., n − 1, 2]``."""
    g = frame_of("poses", poses, formation.n_robots, None)
    return np.stack(_global_goal_xy(formation, g), axis=-1)


def global_error(formation: FormationSpec, poses: np.ndarray | FrameGeometry, d: float) -> np.ndarray:
    """``|p_k − (c0 + R(θ0) p_des)|`` (m) of every follower: ``[..., n − 1]``."""
    g = frame_of("poses", poses, formation.n_robots, d)
    gx, gy = _global_goal_xy(formation, g)
    return lengths(g.rx[..., 1:] - gx, g.ry[..., 1:] - gy)


def chart_error(
    formation: FormationSpec, poses: np.ndarray | FrameGeometry, d: float, shape: str = "parent"
) -> np.ndarray:
    """``(l − l_des, wrap(ψ − ψ_des))`` (m, rad) of every follower: ``[..., n − 1, 2]``.

    One parent, eq. (3): ``l = |p − r|``, ``ψ = arg(p − r) − θ_r``. Two parents, eq. (6):
    ``l21 = |p − r_b|``, ``ψ21 = arg(p − r_b) − arg(r_b − r_a)``; wrap into ``(−π, π]`` (§5).
    With ``shape="leader"`` the desired chart is the slot's: ``l_des = |g_k − r_b|`` and
    ``ψ_des`` the same angle of ``g_k − r_b`` (``r_b`` the last parent, ``g_k`` :func:`global_goal`),
    so ``(l̃, ψ̃) = (|p − r_b| − |g_k − r_b|, wrap(arg(p − r_b) − arg(g_k − r_b)))``.
    """
    g = frame_of("poses", poses, formation.n_robots, d)
    table = parent_table(formation)
    a, b = table.parents[:, 0], table.parents[:, 1]
    fx, fy = g.rx[..., 1:] - g.rx[..., b], g.ry[..., 1:] - g.ry[..., b]  # p − r_b
    if check_shape(shape) == "leader":
        gx, gy = _global_goal_xy(formation, g)
        gx, gy = gx - g.rx[..., b], gy - g.ry[..., b]  # g_k − r_b
        out = np.empty(fx.shape + (2,))
        np.subtract(np.hypot(fx, fy), np.hypot(gx, gy), out=out[..., 0])
        out[..., 1] = wrap_angles(np.arctan2(fy, fx) - np.arctan2(gy, gx))
        return out
    base = g.poses[..., a, 2]  # one parent: θ_r
    two = table.mask[:, 1]
    base[..., two] = np.arctan2(g.ry[..., b[two]] - g.ry[..., a[two]], g.rx[..., b[two]] - g.rx[..., a[two]])
    l_des, psi_des = table.chart_goals[:, 0], table.chart_goals[:, 1]
    out = np.empty(fx.shape + (2,))
    np.subtract(lengths(fx, fy), l_des, out=out[..., 0])
    out[..., 1] = wrap_angles(np.arctan2(fy, fx) - base - psi_des)
    return out


def _pairs(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``n (n − 1) / 2`` pairs ``i < j`` of ``n`` robots as index arrays ``(i, j)``, and per
    robot the pairs it is in, ``[n, n − 1]`` (cached per ``n``)."""
    if n not in _PAIRS:
        i, j = np.triu_indices(n, 1)
        incident = [[q for q in range(len(i)) if r in (i[q], j[q])] for r in range(n)]
        _PAIRS[n] = (i, j, np.array(incident, dtype=np.intp).reshape(n, n - 1))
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
    x, y = poses[..., 0], poses[..., 1]
    gaps = np.hypot(x[..., j] - x[..., i], y[..., j] - y[..., i])  # |c_j − c_i| per pair
    nearest = gaps[..., incident[:, 0]]
    for column in incident.T[1:]:  # the minimum over each robot's n − 1 pairs
        np.minimum(nearest, gaps[..., column], out=nearest)
    return nearest


def in_contact(poses: np.ndarray | FrameGeometry, robot: RobotParams) -> np.ndarray:
    """Whether any two robots touch (centre distance below ``2h``): ``[...]`` bool."""
    return last_axis_min(nearest_distances(poses)) < 2.0 * robot.body_radius


def outside(poses: np.ndarray | FrameGeometry, arena: float | None) -> np.ndarray:
    """Whether any robot's centre is outside the square ``[−arena, arena]²`` (m): ``[...]`` bool."""
    poses = _robot_poses(poses)
    if arena is None:
        return np.zeros(poses.shape[:-2], dtype=bool)
    extent = np.abs(poses[..., :2])  # |X|, |Y| of every robot, a new contiguous array
    return last_axis_max(extent.reshape(extent.shape[:-2] + (-1,))) > arena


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
    shape: str = "parent",
) -> np.ndarray:
    """Reward ``[..., n − 1]`` of every follower for one control step of ``dt`` seconds.

    ``poses[..., n, 3]`` are the true poses after the step (or their
    :class:`~formation_env.geometry.FrameGeometry`), ``action[..., n, 2]`` the commands
    ``(v, ω)`` of the step, both leader first::

        r_k = −[ (e_k / error_scale)² + effort_weight ((v_k/v_max)² + (ω_k/ω_max)²) ] · dt
              − collision_penalty · [follower k touches another robot]

    A caller that has already computed ``local_error(formation, poses, robot.d)`` and
    ``nearest_distances(poses)`` passes them as ``errors`` and ``nearest``. ``shape`` is the env's
    mode (:func:`local_error`: with ``"leader"``, ``e_k`` is the distance from the slot ``g_k``).
    """
    g = frame_of("poses", poses, formation.n_robots, robot.d)
    action = batched("action", action, formation.n_robots, 2)
    e = local_error(formation, g, robot.d, shape) if errors is None else errors
    v, w = action[..., 1:, 0], action[..., 1:, 1]
    effort = (v / robot.v_max) ** 2 + (w / robot.omega_max) ** 2
    cost = ((e / weights.error_scale) ** 2 + weights.effort_weight * effort) * dt
    nearest = nearest_distances(g) if nearest is None else nearest
    touching = nearest[..., 1:] < 2.0 * robot.body_radius
    return -cost - weights.collision_penalty * touching
