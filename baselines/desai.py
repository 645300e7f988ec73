"""Conventional leader-following laws (Desai et al.): separation–bearing and separation–separation.

``docs/navigation-function.md`` §9. Both are input–output linearisations of the
follower's output point, like the navigation-function law, and share its chart
geometry (:mod:`baselines.navigation`):

* **l–ψ** (one parent): drive ``(l, ψ)`` of chart (3) to its goal,
  ``u = F⁻¹ [−a_l l̃ + e·ṙ ; −a_ψ ψ̃ + t·ṙ / l + ω_parent]``;
* **l–l** (two parents ``a``, ``b``): drive the two distances,
  ``[e_paᵀ ; e_pbᵀ] J(θ) u = (−a (l_pa − l_pa,des) + e_pa·ṙ_a , −a (l_pb − l_pb,des) + e_pb·ṙ_b)``,
  whose determinant ``d sin(β_pb − β_pa)`` vanishes whenever ``p`` is on the line through its two
  references — and which cannot tell the formation from its mirror image.

``ṙ`` is the velocity of a parent's reference point: the *feed-forward* of
motion the followers cannot observe. With ``feedforward="none"`` it is dropped;
``"privileged"`` reads the parents' velocities from the env's infos
(``infos[agent]["parent_velocities"]``) — results made so must say so
(:attr:`ConventionalPolicy.label` does). Commands are saturated by one common
factor; the unsaturated peak is kept as a diagnostic. Units: SI.

With ``shape="leader"`` (``leader_follower_v1``) the desired distances and bearing are read at
every call from the relayed leader frame's slot estimate ``ĝ`` (l–ψ: ``(|ĝ − r|, arg(ĝ − r) −
θ_r)``; l–l: ``|ĝ − r_a|``, ``|ĝ − r_b|``); the feed-forward stays the parents' motion, an
approximation of the slot's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from baselines.checks import check_agents, parent_velocities
from baselines.navigation import one_parent_chart, saturate, solve_output
from baselines.observations import Parent, chart_goal, observed_parents, observed_slot
from formation_env.formation import LEADER, FormationSpec
from formation_env.geometry import wrap_angle
from formation_env.observation import check_shape
from formation_env.robot import RobotParams
from formation_env.validation import number

FEEDFORWARD = ("none", "privileged")


def reference_velocity(parent: Parent, velocity: tuple[float, float], is_leader: bool, d: float) -> tuple[float, float]:
    """Velocity of a parent's reference point in the follower's frame, from its body velocity
    ``(v, ω)`` and its relative heading (the leader's centre: ``v e(φ)``; an output point: ``J(φ) u``)."""
    _, _, c, s = parent
    v, w = velocity
    if is_leader:
        return v * c, v * s
    return v * c - d * w * s, v * s + d * w * c


def separation_bearing(
    parent: Parent,
    l_des: float,
    psi_des: float,
    a_l: float,
    a_psi: float,
    d: float,
    parent_velocity: tuple[float, float] | None = None,
    parent_is_leader: bool = True,
) -> tuple[float, float]:
    """The l–ψ law (§9) for one parent seen at ``parent`` (follower frame); feed-forward if
    ``parent_velocity`` is given."""
    chart = one_parent_chart(*parent)
    target_l = -a_l * (chart.l - l_des)
    target_psi = -a_psi * wrap_angle(chart.psi - psi_des)
    if parent_velocity is not None:
        rvx, rvy = reference_velocity(parent, parent_velocity, parent_is_leader, d)
        target_l += chart.grad_l[0] * rvx + chart.grad_l[1] * rvy  # e·ṙ
        target_psi += chart.grad_psi[0] * rvx + chart.grad_psi[1] * rvy + parent_velocity[1]  # t·ṙ/l + ω
    u = solve_output(chart.grad_l, chart.grad_psi, target_l, target_psi, d)
    return (0.0, 0.0) if u is None else u


def separation_separation(
    parent_a: Parent,
    parent_b: Parent,
    l_a_des: float,
    l_b_des: float,
    a: float,
    d: float,
    velocities: tuple[tuple[float, float], tuple[float, float]] | None = None,
    a_is_leader: bool = True,
) -> tuple[tuple[float, float], float]:
    """The l–l law (§9): ``(u, det)`` with ``det = d sin(β_pb − β_pa)``; ``u = (0, 0)`` exactly
    on the singular line, and ``(0, 0)`` with ``det = 0`` when a parent's reference point
    coincides with the output point (its bearing ``e_p·`` is undefined there)."""
    ax, ay, l_a = -parent_a[0], -parent_a[1], math.hypot(parent_a[0], parent_a[1])
    bx, by, l_b = -parent_b[0], -parent_b[1], math.hypot(parent_b[0], parent_b[1])
    if l_a == 0.0 or l_b == 0.0:  # no direction to a parent: the law is singular, like on the line
        return (0.0, 0.0), 0.0
    e_a = (ax / l_a, ay / l_a)
    e_b = (bx / l_b, by / l_b)
    target_a = -a * (l_a - l_a_des)
    target_b = -a * (l_b - l_b_des)
    if velocities is not None:
        rax, ray = reference_velocity(parent_a, velocities[0], a_is_leader, d)
        rbx, rby = reference_velocity(parent_b, velocities[1], False, d)
        target_a += e_a[0] * rax + e_a[1] * ray
        target_b += e_b[0] * rbx + e_b[1] * rby
    det = d * (e_a[0] * e_b[1] - e_a[1] * e_b[0])
    u = solve_output(e_a, e_b, target_a, target_b, d, min_det=0.0)
    return ((0.0, 0.0) if u is None else u), det


@dataclass
class ConventionalDiagnostics:
    """What one follower's law did at its last call."""

    law: str  #: "l-psi" or "l-l"
    commanded: tuple[float, float]  #: (v, ω) before saturation
    saturation: float  #: the common factor applied
    det: float = math.nan  #: l–l determinant d sin(β_pb − β_pa)
    peak_commanded_omega: float = 0.0  #: largest |ω| commanded (unsaturated) since reset, rad/s


class ConventionalPolicy:
    """Desai's laws on ``leader_follower_v0`` observations: ``policy(obs, infos) -> actions``.

    ``two_parent_law="l-l"`` drives followers with two parents by separation–separation;
    ``"l-psi"`` drives every follower by separation–bearing to its *first* parent.
    """

    law_name = "conventional"

    def __init__(
        self,
        formation: FormationSpec,
        robot: RobotParams,
        feedforward: str = "none",
        two_parent_law: str = "l-l",
        a_l: float = 3.0,
        a_psi: float = 3.0,
        a: float = 3.0,
        shape: str = "parent",
    ) -> None:
        if feedforward not in FEEDFORWARD:
            raise ValueError(f"feedforward must be one of {list(FEEDFORWARD)}, got {feedforward!r}")
        if two_parent_law not in ("l-l", "l-psi"):
            raise ValueError(f"two_parent_law must be 'l-l' or 'l-psi', got {two_parent_law!r}")
        for name, value in (("a_l", a_l), ("a_psi", a_psi), ("a", a)):
            number(f"gain {name}", value, positive=True)
        self.formation, self.robot = formation, robot
        #: "leader": every call's desired distances and bearing from the relayed leader frame's slot
        self.shape = check_shape(shape)
        self.feedforward, self.two_parent_law = feedforward, two_parent_law
        self.a_l, self.a_psi, self.a = float(a_l), float(a_psi), float(a)
        self.agents = list(formation.agents)
        self._plan = []
        for k, agent in enumerate(self.agents, start=1):
            parents = formation.parents(k)
            offsets = formation.desired_offsets(k)
            law = "l-l" if len(parents) == 2 and two_parent_law == "l-l" else "l-psi"
            self._plan.append((agent, law, parents, offsets))
        self.diagnostics: dict[str, ConventionalDiagnostics] = {}
        self._peak: dict[str, float] = {}

    @property
    def privileged(self) -> bool:
        """Whether the policy reads velocities the followers cannot observe."""
        return self.feedforward == "privileged"

    @property
    def label(self) -> str:
        """A name for tables and plots that says whether feed-forward was privileged."""
        base = "l-l" if self.two_parent_law == "l-l" else "l-psi"
        return f"{base} + privileged feed-forward" if self.privileged else base

    @classmethod
    def for_env(cls, env: Any, **options: Any) -> ConventionalPolicy:
        """The policy for ``env`` in the env's shape mode."""
        spec = env.unwrapped.spec
        options.setdefault("shape", spec.shape)
        return cls(spec.formation, spec.robot, **options)

    def reset(self, seed: int | None = None) -> None:
        self.diagnostics = {}
        self._peak = {}

    def _inputs(
        self, observations: dict[str, np.ndarray], infos: dict | None
    ) -> dict[str, tuple[list[Parent], tuple[tuple[float, float], ...] | None, tuple[float, float] | None]]:
        """Every observed follower's parents, (privileged) parent velocities and (``shape="leader"``)
        slot estimate, all checked before any state changes: ``ValueError`` naming the follower
        (:mod:`baselines.observations`, :mod:`baselines.checks`)."""
        check_agents(self.agents, observations, f"the {self.label} policy")
        if self.privileged and infos is None:
            raise ValueError("feedforward='privileged' needs the env's infos: call policy(obs, infos)")
        out = {}
        for agent, _, parents, _ in self._plan:
            if agent in observations:
                seen = observed_parents(agent, observations[agent], len(parents), self.shape)
                slot = observed_slot(agent, observations[agent]) if self.shape == "leader" else None
                out[agent] = (seen, parent_velocities(agent, infos, len(parents)) if self.privileged else None, slot)
        return out

    def __call__(self, observations: dict[str, np.ndarray], infos: dict | None = None) -> dict[str, np.ndarray]:
        """``(v, ω)`` (m/s, rad/s, float32) of every observed follower; ``ValueError`` naming the
        follower for an unknown agent, an observation contradicting the formation, or (privileged)
        infos without its parents' velocities."""
        inputs = self._inputs(observations, infos)
        robot, d = self.robot, self.robot.d
        actions = {}
        for agent, law, parents, offsets in self._plan:
            if agent not in inputs:
                continue
            seen, velocities, slot = inputs[agent]
            det = math.nan
            if law == "l-l":
                if slot is None:
                    l_a, l_b = math.hypot(*offsets[0]), math.hypot(*offsets[1])
                else:  # the slot's distances from the parents (follower frame)
                    l_a = math.hypot(slot[0] - seen[0][0], slot[1] - seen[0][1])
                    l_b = math.hypot(slot[0] - seen[1][0], slot[1] - seen[1][1])
                (v, w), det = separation_separation(
                    seen[0], seen[1], l_a, l_b, self.a, d, velocities, parents[0] == LEADER,
                )
            else:
                ox, oy = offsets[0]
                l_des, psi_des = math.hypot(ox, oy), math.atan2(oy, ox)
                if slot is not None:  # the slot's distance and bearing from the first parent
                    l_des, psi_des = chart_goal(seen[:1], slot)
                v, w = separation_bearing(
                    seen[0], l_des, psi_des, self.a_l, self.a_psi, d,
                    None if velocities is None else velocities[0], parents[0] == LEADER,
                )
            sv, sw, factor = saturate(v, w, robot.v_max, robot.omega_max, "scale")
            peak = max(self._peak.get(agent, 0.0), abs(w))
            self._peak[agent] = peak
            self.diagnostics[agent] = ConventionalDiagnostics(law, (v, w), factor, det, peak)
            actions[agent] = np.array((sv, sw), dtype=np.float32)
        return actions


class SeparationBearingPolicy(ConventionalPolicy):
    """l–ψ for every follower, to its first parent (§9)."""

    def __init__(self, formation: FormationSpec, robot: RobotParams, **options: Any) -> None:
        super().__init__(formation, robot, two_parent_law="l-psi", **options)


class SeparationSeparationPolicy(ConventionalPolicy):
    """l–l for followers with two parents, l–ψ for those with one (§9): serves every preset."""

    def __init__(self, formation: FormationSpec, robot: RobotParams, **options: Any) -> None:
        super().__init__(formation, robot, two_parent_law="l-l", **options)


def ll_determinant(p: Sequence[float], r_a: Sequence[float], r_b: Sequence[float], d: float) -> float:
    """``d sin(β_pb − β_pa)`` for an output point ``p`` and references ``r_a, r_b`` (any frame)."""
    beta_a = math.atan2(p[1] - r_a[1], p[0] - r_a[0])
    beta_b = math.atan2(p[1] - r_b[1], p[0] - r_b[0])
    return d * math.sin(beta_b - beta_a)
