"""Starting states: poses ``(x, y, θ)`` of every robot (leader first), metres and radians.

========================= ===============================================================
``init=``                 start
========================= ===============================================================
``"formation"``           the leader at the origin heading +x, followers at their goals
``"random"``              followers within ``spread`` (m) of their goals, random headings,
                          never overlapping (seeded by the env's reset seed)
``"paper_outside"``       the paper's Fig. 12 start (``docs/navigation-function.md`` §10): follower 2 outside first
``"paper_inside"``        the paper's Fig. 13 start: follower 2 passes through the gap
callable                  ``f(rng, formation, robot) -> [(x, y, θ), ...]`` for all robots
========================= ===============================================================

The paper's starts need a formation of two followers in which follower 2 has
parents (leader, follower 1), such as the ``triangle``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from formation_env.formation import FormationSpec
from formation_env.geometry import centre_from_output_point, overlapping_pair
from formation_env.robot import RobotParams

Pose = tuple[float, float, float]
InitFn = Callable[[np.random.Generator, FormationSpec, RobotParams], Sequence[Pose]]

INITS: tuple[str, ...] = ("formation", "random", "paper_outside", "paper_inside")

#: extra gap (m) between bodies in a random start
RANDOM_MARGIN = 0.02


def formation_start(formation: FormationSpec, robot: RobotParams) -> list[Pose]:
    return [(cx, cy, 0.0) for cx, cy in formation.desired_centres(robot.d)]


def random_start(
    rng: np.random.Generator, formation: FormationSpec, robot: RobotParams, spread: float = 0.5
) -> list[Pose]:
    """Followers' centres uniform in a disc of radius ``spread`` about their goals."""
    min_gap = 2.0 * robot.body_radius + RANDOM_MARGIN
    goals = formation.desired_centres(robot.d)
    poses: list[Pose] = [(0.0, 0.0, 0.0)]
    for gx, gy in goals[1:]:
        for _ in range(10_000):
            r = spread * math.sqrt(rng.random())
            a = rng.uniform(-math.pi, math.pi)
            x, y = gx + r * math.cos(a), gy + r * math.sin(a)
            if all(math.hypot(x - px, y - py) >= min_gap for px, py, _ in poses):
                poses.append((x, y, float(rng.uniform(-math.pi, math.pi))))
                break
        else:  # pragma: no cover - needs an absurdly dense formation
            raise ValueError("could not place robots without overlap: increase the formation's size")
    return poses


def _paper_formation_check(formation: FormationSpec, init: str) -> None:
    if formation.n_followers != 2 or formation.parents(1) != (0,) or formation.parents(2) != (0, 1):
        raise ValueError(
            f"init={init!r} is the paper's start for two followers, follower_2 with parents "
            f"(leader, follower_1) such as the 'triangle'; formation {formation.name!r} is not"
        )


def paper_outside_start(formation: FormationSpec, robot: RobotParams) -> list[Pose]:
    """Fig. 12: ``c1 = (−0.8, 0.15), θ1 = 0``; ``c2 = (−0.9, −0.7), θ2 = 0.3``."""
    _paper_formation_check(formation, "paper_outside")
    return [(0.0, 0.0, 0.0), (-0.8, 0.15, 0.0), (-0.9, -0.7, 0.3)]


def paper_inside_start(formation: FormationSpec, robot: RobotParams) -> list[Pose]:
    """Fig. 13: ``p1 = p1des``, ``θ1 = 0``; ``p2 = (−0.30, 0.45)``, ``θ2 = 0``."""
    _paper_formation_check(formation, "paper_inside")
    p1 = formation.followers[0].desired
    c1 = centre_from_output_point(p1[0], p1[1], 0.0, robot.d)
    c2 = centre_from_output_point(-0.30, 0.45, 0.0, robot.d)
    return [(0.0, 0.0, 0.0), (c1[0], c1[1], 0.0), (c2[0], c2[1], 0.0)]


def check_init_name(init: str | InitFn, formation: FormationSpec) -> None:
    """Raise ``ValueError`` for an unknown name or a paper start on the wrong formation."""
    if callable(init):
        return
    if not isinstance(init, str) or init not in INITS:
        raise ValueError(f"init must be one of {list(INITS)} or a callable, got {init!r}")
    if init.startswith("paper"):
        _paper_formation_check(formation, init)


def make_start(
    init: str | InitFn, rng: np.random.Generator, formation: FormationSpec, robot: RobotParams
) -> list[Pose]:
    """Poses of every robot for ``init``; a callable's result is validated (shape, finite, no overlap)."""
    if init == "formation":
        return formation_start(formation, robot)
    if init == "random":
        return random_start(rng, formation, robot)
    if init == "paper_outside":
        return paper_outside_start(formation, robot)
    if init == "paper_inside":
        return paper_inside_start(formation, robot)
    poses = np.asarray(init(rng, formation, robot), dtype=float)
    if poses.shape != (formation.n_robots, 3):
        raise ValueError(
            f"init callable must return {formation.n_robots} poses (x, y, θ), leader first; "
            f"got an array of shape {poses.shape}"
        )
    if not np.all(np.isfinite(poses)):
        raise ValueError("init callable returned a pose that is not finite")
    pair = overlapping_pair(poses, 2.0 * robot.body_radius)
    if pair is not None:
        i, j, gap = pair
        raise ValueError(f"init callable: robots {i} and {j} overlap (centre distance {gap:.4f} m < 2h)")
    return [tuple(map(float, p)) for p in poses]
