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
parents (leader, follower 1), such as the ``triangle``. The names are the entries of
:data:`INITS` (a registry of ``f(rng, formation, robot, arena) -> poses``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from formation_env.formation import FormationSpec
from formation_env.geometry import centre_from_output_point, overlapping_pair
from formation_env.registry import Registry
from formation_env.robot import RobotParams

Pose = tuple[float, float, float]
InitFn = Callable[[np.random.Generator, FormationSpec, RobotParams], Sequence[Pose]]

#: a named start: ``f(rng, formation, robot, arena) -> poses`` (``arena``: half side in m, or ``None``)
StartFn = Callable[[np.random.Generator, FormationSpec, RobotParams, float | None], list[Pose]]

#: extra gap (m) between bodies in a random start
RANDOM_MARGIN = 0.02
#: draws per follower, and whole placements, before a random start gives up
RANDOM_DRAWS = 1000
RANDOM_PLACEMENTS = 20


def formation_start(formation: FormationSpec, robot: RobotParams) -> list[Pose]:
    return [(cx, cy, 0.0) for cx, cy in formation.desired_centres(robot.d)]


def check_random_start(formation: FormationSpec, robot: RobotParams, arena: float | None) -> None:
    """``ValueError`` if ``init="random"`` cannot hold: the goals themselves must be a random start
    (bodies ``2h + RANDOM_MARGIN`` apart, wholly inside the arena), so that every draw of
    :func:`random_start` has room about them."""
    min_gap = 2.0 * robot.body_radius + RANDOM_MARGIN
    centres = formation.desired_centres(robot.d)
    for i, (x, y) in enumerate(centres):
        if arena is not None and max(abs(x), abs(y)) > arena - robot.body_radius:
            raise ValueError(
                f"init='random': robot {i}'s goal ({x:.3f}, {y:.3f}) m leaves no room for its body "
                f"(radius {robot.body_radius} m) in the arena (half-width {arena} m); use a larger arena"
            )
        for j in range(i):
            gap = math.hypot(x - centres[j][0], y - centres[j][1])
            if gap < min_gap:
                raise ValueError(
                    f"init='random': the goals of robots {j} and {i} are {gap:.3f} m apart, closer than "
                    f"2h + {RANDOM_MARGIN} = {min_gap:.3f} m; random starts need bodies apart"
                )


def random_start(
    rng: np.random.Generator,
    formation: FormationSpec,
    robot: RobotParams,
    spread: float = 0.5,
    arena: float | None = None,
) -> list[Pose]:
    """Followers' centres uniform in a disc of radius ``spread`` (m) about their goals, bodies
    ``2h + RANDOM_MARGIN`` apart and, with an ``arena`` half-width (m), wholly inside it.

    Rejection sampling: up to ``RANDOM_DRAWS`` draws per follower, and ``RANDOM_PLACEMENTS``
    placements of all followers, then ``ValueError``. With an arena far larger than the
    formation no draw is rejected for the arena, so such starts do not depend on ``arena``."""
    min_gap = 2.0 * robot.body_radius + RANDOM_MARGIN
    room = math.inf if arena is None else arena - robot.body_radius
    goals = formation.desired_centres(robot.d)
    for _ in range(RANDOM_PLACEMENTS):
        poses: list[Pose] = [(0.0, 0.0, 0.0)]
        for gx, gy in goals[1:]:
            for _ in range(RANDOM_DRAWS):
                r = spread * math.sqrt(rng.random())
                a = rng.uniform(-math.pi, math.pi)
                x, y = gx + r * math.cos(a), gy + r * math.sin(a)
                if abs(x) <= room and abs(y) <= room and all(
                    math.hypot(x - px, y - py) >= min_gap for px, py, _ in poses
                ):
                    poses.append((x, y, float(rng.uniform(-math.pi, math.pi))))
                    break
            else:  # this follower found no room: place all of them again
                break
        else:
            return poses
    raise ValueError(
        f"init='random': found no start with bodies {min_gap:.3f} m apart inside the arena "
        f"(half-width {arena} m) in {RANDOM_PLACEMENTS} placements; use a larger arena or init='formation'"
    )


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


#: the named starts of ``init=`` (the table of the module docstring), in that order
INITS: Registry[StartFn] = Registry("start")
INITS.register("formation", lambda rng, formation, robot, arena: formation_start(formation, robot),
               summary="the leader at the origin, followers at their goals")
INITS.register("random", lambda rng, formation, robot, arena: random_start(rng, formation, robot, arena=arena),
               summary="followers near their goals, random headings, no overlap")
INITS.register("paper_outside", lambda rng, formation, robot, arena: paper_outside_start(formation, robot),
               summary="the paper's Fig. 12 start")
INITS.register("paper_inside", lambda rng, formation, robot, arena: paper_inside_start(formation, robot),
               summary="the paper's Fig. 13 start")


def _real_array(poses: object, n: int) -> np.ndarray:
    """``poses`` as a float array, or ``ValueError`` for entries that are not real numbers."""
    expected = f"{n} poses (x, y, θ) of real numbers (m, rad), leader first"
    try:
        raw = np.asarray(poses)
    except (TypeError, ValueError) as err:  # ragged nesting
        raise ValueError(f"start poses must be {expected}; got {poses!r} ({err})") from None
    if raw.dtype.kind not in "fiu":  # bool, complex, str, object (dicts, None, …)
        raise ValueError(f"start poses must be {expected}; got {poses!r} (dtype {raw.dtype})")
    return raw.astype(float)


#: the named starts that draw nothing at random: the env checks up front that they fit its arena
FIXED_INITS = ("formation", "paper_outside", "paper_inside")


def check_start_fits(init: str | InitFn, formation: FormationSpec, robot: RobotParams, arena: float | None) -> None:
    """``ValueError`` naming ``init`` and the arena if ``init``, one of :data:`FIXED_INITS`, puts a
    robot's centre outside the arena (half-width ``arena`` m), so that an env refuses such a start
    when it is made, not at its first reset; ``"random"`` keeps inside by construction
    (:func:`check_random_start`), a callable's poses are checked at each reset."""
    if arena is None or not isinstance(init, str) or init not in FIXED_INITS:
        return
    poses = INITS[init](np.random.default_rng(0), formation, robot, arena)
    i = first_outside(poses, arena)
    if i is not None:
        x, y, _ = poses[i]
        raise ValueError(f"init={init!r} starts robot {i} at ({x:g}, {y:g}) m, outside the arena "
                         f"(half-width {arena} m): use a larger arena or another start")


def first_outside(poses: Sequence[Pose], arena: float | None) -> int | None:
    """The index of the first robot whose centre is outside the arena (half-width ``arena`` m),
    ``None`` if every one is inside or there is no arena."""
    if arena is not None:
        for i, (x, y, _) in enumerate(poses):
            if not (-arena <= x <= arena and -arena <= y <= arena):
                return i
    return None


def check_init_name(init: str | InitFn, formation: FormationSpec) -> None:
    """Raise ``ValueError`` for an unknown name or a paper start on the wrong formation."""
    if callable(init):
        return
    if not isinstance(init, str) or init not in INITS:
        raise ValueError(f"init must be one of {INITS.names()} or a callable, got {init!r}")
    if init.startswith("paper"):
        _paper_formation_check(formation, init)


def make_start(
    init: str | InitFn,
    rng: np.random.Generator,
    formation: FormationSpec,
    robot: RobotParams,
    arena: float | None = None,
) -> list[Pose]:
    """Poses of every robot for ``init``; a callable's result is validated (real numbers, shape,
    finite, no overlap), with ``ValueError`` for anything else."""
    if isinstance(init, str):
        return INITS[init](rng, formation, robot, arena)
    poses = _real_array(init(rng, formation, robot), formation.n_robots)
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
