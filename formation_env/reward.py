"""Formation errors and the LFS-style reward (from true poses, never from noisy ones).

They are computed every step by :class:`formation_env.frame.FrameKernel`.

Errors of follower ``k`` (metres):

* **local** — distance of its output point from the point its parents' *actual*
  poses ask for: one parent carries the desired offset in its own frame
  (chart (3)); two parents carry the desired triangle on their actual base
  (chart (6)). This is what the follower's own controller can correct.
* **global** — distance from the leader-anchored formation ``c0 + R(θ0) p_des``.
* **chart** — ``(l̃, ψ̃) = (l − l_des, wrap(ψ − ψ_des))`` in the chart of ``docs/navigation-function.md`` §2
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

from formation_env.validation import number

#: allowed ``error_scale`` (m): from a micrometre (below any measurement) to a kilometre. With the
#: errors an env can produce (< 1e5 m) and ``dt ≤ 1`` s, ``(e / error_scale)² dt < 1e22``: finite
ERROR_SCALE_RANGE = (1e-6, 1e3)
#: largest ``effort_weight`` and ``collision_penalty``: the effort term is at most ``2 w dt`` (the
#: commands are clipped to the action box), so every reward stays finite
MAX_WEIGHT = 1e9


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the reward (see the module docstring); ``ValueError`` outside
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
