"""Worlds: where robots move. Each resets to poses, integrates body velocities for one
control period and exposes the poses as flat lists ``x``, ``y``, ``theta`` (m, rad).

* :class:`KinematicWorld` — exact unicycle arcs; robots pass through each other
  (contacts are only detected by the env).
* :class:`PymunkWorld` — rigid discs in pymunk with top-down friction, finite
  traction and real contacts.

:data:`WORLDS` is the catalogue the env's ``dynamics=`` reads: each entry is a
:class:`WorldFactory` called with the number of robots and the env's settings by
keyword. A new world is a module plus one line::

    WORLDS.register("mine", lambda n, *, dt, **_: MyWorld(n, dt), summary="...")
"""

from __future__ import annotations

from typing import Any, Protocol

from formation_env.registry import Registry
from formation_env.robot import RobotParams
from formation_env.worlds.kinematic import KinematicWorld
from formation_env.worlds.physics import PymunkWorld


class WorldFactory(Protocol):
    """Builds a world of ``n`` robots, leader first. Keywords: ``robot`` (:class:`RobotParams`),
    ``dt`` (control period, s), ``physics_substeps``, ``arena`` (half side, m, or ``None``) and
    ``walls`` (bool); a world ignores the ones it does not use. The world has ``reset(poses)``,
    ``step(v, ω)``, the pose lists ``x, y, theta`` and ``close()``."""

    def __call__(self, n: int, *, robot: RobotParams, dt: float, physics_substeps: int,
                 arena: float | None, walls: bool) -> Any: ...


def _pymunk(n: int, *, robot: RobotParams, dt: float, physics_substeps: int, arena: float | None,
            walls: bool) -> PymunkWorld:
    return PymunkWorld(robot, n, dt, physics_substeps, arena, walls)


def _kinematic(n: int, *, dt: float, **_: Any) -> KinematicWorld:
    return KinematicWorld(n, dt)


#: the worlds by name, in the order the command line offers them and ``--dynamics both`` runs them
#: (the exact model first); the env's default is ``"pymunk"``
WORLDS: Registry[WorldFactory] = Registry("world")
WORLDS.register("kinematic", _kinematic, summary="exact unicycle arcs; robots pass through each other")
WORLDS.register("pymunk", _pymunk, summary="rigid discs with friction, finite traction and contacts")

__all__ = ["WORLDS", "KinematicWorld", "PymunkWorld", "WorldFactory"]
