"""Worlds: where robots move. Each resets to poses, integrates body velocities for one
control period and exposes the poses as flat lists ``x``, ``y``, ``theta`` (m, rad).

* :class:`KinematicWorld` — exact unicycle arcs; robots pass through each other
  (contacts are only detected by the env).
* :class:`PymunkWorld` — rigid discs in pymunk with top-down friction, finite
  traction and real contacts.
"""

from formation_env.worlds.kinematic import KinematicWorld
from formation_env.worlds.physics import PymunkWorld

__all__ = ["KinematicWorld", "PymunkWorld"]
