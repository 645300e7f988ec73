"""The navigation-function controller as a policy on ``leader_follower_v0`` observations.

``NavigationFunctionPolicy.for_env(env)`` reads the formation and robot
parameters from ``env.unwrapped.spec`` once; at every step it acts from the
observations alone (the parents' reference points and headings relative to
each follower), through the pure math of :mod:`baselines.navigation`. It keeps,
per follower, the active navigation function, the branch of ``ψ̃``, whether
it is recovering and whether it is at rest in the robot's dead band (§11);
``reset()`` clears them.

In an env with ``shape="leader"`` (``leader_follower_v1``) the policy reads each follower's
chart goal from its relayed leader frame at every step (:func:`baselines.observations.chart_goal`
of :func:`~baselines.observations.observed_slot`) and hands it to the follower's controller,
which keeps its barriers around the real parents (§12 of the docs); with ``shape="parent"``
the goals are the formation's constants, as in the paper.

``policy.batch(obs, fresh)`` is the same law over a whole batch of envs, ``obs`` of shape
``(num_envs, n_followers, m)`` as :func:`formation_env.leader_follower_v0.vector_env` (``m = 16 +
3 K``, ``shape="parent"``) or :func:`formation_env.leader_follower_v1.vector_env` (``m = 20 + 3 K``,
``shape="leader"``; the chart goals and their constants rebuilt per row at every call,
:meth:`BatchFollowerController.goal_geometry`) returns them, answering
``(num_envs, n_followers, 2)``: :class:`BatchFollowerController` keeps the
switching state above per env and follower as arrays, on the math of :mod:`baselines.nf_batch`
(the twin of :mod:`baselines.navigation`, which stays the reference); ``fresh`` marks the envs
whose episode just (re)started, as in :meth:`baselines.learned.NumpyMLPPolicy.batch`.

Options (all validated; § are sections of ``docs/navigation-function.md``):

==================== ========================== ==================================================
option               values (default first)     meaning
==================== ========================== ==================================================
``clearance``        ``"paper"``, ``"safe"``    barriers of the two-parent functions (§7)
``inside_rate``      ``"product"``, ``"gradient"``  ρ of the inside function (§3)
``a_in``             ``"paper"``, ``"uniform"`` the inside function's inner barrier (§3)
``scaling``          ``True``, ``False``        the scaling (12) by ``s = l10des / l10``
``saturation``       ``"scale"``, ``"clip"``, ``"none"``  how commands meet the robot's limits (§6)
``k1, k2, ka, kb``   3, 3, 0.05, 0.02           gains (§10)
``a1``               ``2h + d`` (``2h + 2d``)   barrier of one-parent followers (leader parent)
``ridge_delta``      0 (0.05 with pose noise)   hysteresis at the ``ψ̃ = ±π`` ridge (§5), rad
``recovery_speed``   0.1                        speed of the output point outside every domain, m/s
``dead_band``        ``"lift"``, ``"none"``     compensate the robot's wheel dead band (§11)
``lift_margin``      1.2                        a lifted command's faster wheel turns at this
                                                multiple of the dead band
``rest_within``      0.0003                     come to rest (no lift) within this distance of
                                                the local goal, m (§11)
``wake_beyond``      0.0008                     leave rest beyond this distance, m
``rest_share``       0.2                        within ``wake_beyond``, also rest where the
                                                law's faster wheel is below this share of the band
==================== ========================== ==================================================
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from baselines import nf_batch as nfb
from baselines.barriers import OneParentGeometry, TwoParentGeometry, one_parent_geometry, two_parent_geometry
from baselines.checks import check_agents
from baselines.navigation import (
    Evaluation,
    Gains,
    branch,
    chart_command,
    evaluate_one_parent,
    evaluate_two_parents,
    goal_distance,
    lift_dead_band,
    recovery_direction,
    saturate,
)
from baselines.nf_batch import OneParentRows, TwoParentRows, one_parent_rows, two_parent_rows
from baselines.observations import (
    MASK_THRESHOLD,
    SLOTS,
    ChartGoal,
    Parent,
    chart_goal,
    chart_goal_point,
    chart_goals,
    observed_parents,
    observed_slot,
    parents_from_poses,
    slot_from_poses,
)
from formation_env.formation import LEADER, FormationSpec
from formation_env.observation import HEADING, MASK, NEIGHBOUR_SIZE, REF, check_shape, layout_of_size, neighbour_start
from formation_env.robot import RobotParams, wheel_speeds
from formation_env.validation import number

#: keep the active function unless the other is smaller by more than this (§3, switching)
SWITCH_HYSTERESIS = 1e-5
#: only enter a function whose l is this share of its barrier gap away from its barriers (§3, §4)
SWITCH_MARGIN = 0.1
#: a one-parent chart goal from the leader frame keeps at least this share of the nominal gap
#: ``l_des − a1`` above the barrier ``a1`` (§12): the barrier function needs ``l_des > a1``
GOAL_FLOOR = 0.5
#: a two-parent chart goal is magnified by the scaling (12) only where the parents are this far
#: apart (m); closer, the goal's triangle is taken as observed
GOAL_SCALING_MIN = 1e-9


#: a length (m) or an array of lengths, one per row
Length = TypeVar("Length", float, np.ndarray)


def goal_floor(a: Length, l_des: Length) -> Length:
    """The least ``l_des`` (m) of a one-parent chart goal from the leader frame: ``a1 +``
    :data:`GOAL_FLOOR` ``(l_des − a1)`` of the formation's constants (§12); floats or arrays
    alike, the one statement of the rule for :class:`FollowerController` and its batch twin."""
    return a + GOAL_FLOOR * (l_des - a)

_CHOICES = {
    "clearance": ("paper", "safe"),
    "inside_rate": ("product", "gradient"),
    "a_in": ("paper", "uniform"),
    "saturation": ("scale", "clip", "none"),
    "dead_band": ("lift", "none"),
}


@dataclass(frozen=True)
class NFOptions:
    """Options of the controller (see the module docstring); validated on construction."""

    clearance: str = "paper"
    inside_rate: str = "product"
    a_in: str = "paper"
    scaling: bool = True
    saturation: str = "scale"
    gains: Gains = field(default_factory=Gains)
    a1: float | None = None
    ridge_delta: float = 0.0
    recovery_speed: float = 0.1
    dead_band: str = "lift"
    lift_margin: float = 1.2
    rest_within: float = 3e-4
    wake_beyond: float = 8e-4
    rest_share: float = 0.2

    def __post_init__(self) -> None:
        for name, allowed in _CHOICES.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {list(allowed)}, got {getattr(self, name)!r}")
        if not isinstance(self.scaling, bool):
            raise ValueError(f"scaling must be True or False, got {self.scaling!r}")
        for name in ("ridge_delta", "recovery_speed"):
            number(name, getattr(self, name), minimum=0.0)
        if self.a1 is not None:
            number("a1 (a length in metres, or None)", self.a1)
        number("lift_margin", self.lift_margin, minimum=1.0, maximum=10.0)
        number("rest_within (m)", self.rest_within, minimum=0.0, maximum=1.0)
        number("wake_beyond (m)", self.wake_beyond, minimum=0.0, maximum=1.0)
        number("rest_share", self.rest_share, minimum=0.0, maximum=1.0)
        if not self.wake_beyond >= self.rest_within:
            raise ValueError(
                f"wake_beyond ({self.wake_beyond} m) must be at least rest_within ({self.rest_within} m): "
                "a follower at rest must not wake at once"
            )


@dataclass
class Diagnostics:
    """What one follower's controller did at its last call."""

    mode: str = "nf"  #: "nf" (a navigation function acts) or "recovery" (§4)
    active: str | None = None  #: "one", "outside" or "inside"
    V: dict[str, float] = field(default_factory=dict)  #: every function's value (inf off its domain)
    psi_error: float = math.nan  #: ψ̃ on the branch used (rad)
    commanded: tuple[float, float] = (0.0, 0.0)  #: (v, ω) before saturation
    saturation: float = 1.0  #: common factor applied (scale), 0 if clipped, 1 if none
    lift: float = 1.0  #: factor λ ≥ 1 by which the dead-band compensation lifted the command (§11)
    resting: bool = False  #: at rest: the command is the law's own, unlifted, inside the band (§11)
    switches: int = 0  #: function switches since reset


def _robot_constants(controller: Any, robot: RobotParams, options: NFOptions, first_parent_is_leader: bool) -> None:
    """The robot's constants a controller (scalar or batched) reads: output-point offset ``d``,
    body radius ``h`` (m), limits (m/s, rad/s), wheel base (m) and, with ``dead_band="lift"``, the
    band (m/s) and the lifted wheel speed (§11)."""
    controller.d, controller.h = robot.d, robot.body_radius
    controller.first_parent_is_leader = first_parent_is_leader
    controller.v_max, controller.omega_max = robot.v_max, robot.omega_max
    controller.wheel_base = robot.wheel_base
    controller.band = robot.dead_band if options.dead_band == "lift" else 0.0
    controller.lift_target = min(options.lift_margin * controller.band, robot.wheel_speed_max)
    controller.options = options


class FollowerController:
    """The law of one follower with one or two parents; stateful (§3 switching, §4, §5)."""

    def __init__(
        self,
        geometry: OneParentGeometry | TwoParentGeometry,
        robot: RobotParams,
        options: NFOptions,
        first_parent_is_leader: bool = True,
    ) -> None:
        self.geometry = geometry
        self.two = isinstance(geometry, TwoParentGeometry)
        _robot_constants(self, robot, options, first_parent_is_leader)
        self.reset()

    def reset(self) -> None:
        self.active: str | None = None
        self.recovering = False
        self.previous_psi: float | None = None
        self.switches = 0
        self.resting = False
        self.last_lift: tuple[float, float] | None = None

    def goal_geometry(
        self, parents: Sequence[Parent], goal: ChartGoal | None
    ) -> tuple[OneParentGeometry | TwoParentGeometry, tuple[float, float] | None]:
        """The chart constants for a per-call chart goal (§12) and the goal point (follower frame);
        ``goal = None``: the formation's constants and no point.

        One parent: ``(l_des, ψ_des) = goal``, ``l_des`` kept at least :data:`GOAL_FLOOR` of the
        nominal gap above the barrier ``a1``. Two parents: the constants of §3 for the triangle of
        the parents and the goal point, magnified by the scaling (12) ``s = l10des / l10`` (so
        that ``l10des`` stays the formation's); where those constants are infeasible (a goal
        too close to the parents' segment, or too near a parent) the formation's are kept."""
        if goal is None:
            return self.geometry, None
        point = chart_goal_point(parents, goal)
        g = self.geometry
        if not self.two:
            return OneParentGeometry(l_des=max(goal.l, goal_floor(g.a, g.l_des)), psi_des=goal.psi, a=g.a), point
        (ax, ay, _, _), (bx, by, _, _) = parents
        l10 = math.hypot(bx - ax, by - ay)
        s = g.l10des / l10 if self.options.scaling and l10 > GOAL_SCALING_MIN else 1.0
        px, py = point
        try:
            geometry = two_parent_geometry(
                (s * (px - ax), s * (py - ay)), (s * (px - bx), s * (py - by)), self.h, self.d,
                self.first_parent_is_leader, self.options.clearance, self.options.a_in,
            )
        except ValueError:
            geometry = g
        return geometry, point

    def evaluate(
        self, parents: Sequence[Parent], geometry: OneParentGeometry | TwoParentGeometry | None = None
    ) -> dict[str, Evaluation]:
        """Every navigation function of this follower at the current relative poses (``geometry``:
        per-call constants, :meth:`goal_geometry`; default the formation's)."""
        o = self.options
        geometry = self.geometry if geometry is None else geometry
        if self.two:
            (ax, ay, _, _), (bx, by, _, _) = parents
            outside, inside = evaluate_two_parents(ax, ay, bx, by, geometry, o.gains, o.scaling, o.inside_rate)
            return {"outside": outside, "inside": inside}
        rx, ry, c, s = parents[0]
        return {"one": evaluate_one_parent(rx, ry, c, s, geometry, o.gains)}

    def _choose(self, evals: dict[str, Evaluation]) -> str | None:
        """The function to act with, or ``None`` to recover (§3 switching, §4)."""
        usable = {name: e for name, e in evals.items() if math.isfinite(e.V)}
        if self.active is None or self.active not in usable:
            # entering: from a fresh start any domain will do; after recovery or leaving a
            # domain, only one we are well inside (the log barrier's gradient is steep near it)
            need = SWITCH_MARGIN if (self.recovering or self.active is not None) else 0.0
            eligible = {name: e for name, e in usable.items() if e.margin >= need}
            if not eligible:
                return None
            return min(eligible, key=lambda name: eligible[name].V)
        current = usable[self.active]
        best = self.active
        for name, e in usable.items():
            if name != self.active and e.margin >= SWITCH_MARGIN and e.V < current.V - SWITCH_HYSTERESIS:
                best = name
        return best

    def command(
        self, parents: Sequence[Parent], goal: ChartGoal | None = None
    ) -> tuple[float, float, Diagnostics]:
        """``(v, ω)`` (m/s, rad/s) for parents seen at ``parents`` (follower frame), and diagnostics;
        ``goal`` is this call's chart goal (``shape="leader"``, §12), ``None`` the formation's."""
        o = self.options
        geometry, point = self.goal_geometry(parents, goal)
        evals = self.evaluate(parents, geometry)
        choice = self._choose(evals)
        diag = Diagnostics(V={name: e.V for name, e in evals.items()})
        u = None
        if choice is not None:
            e = evals[choice]
            psi = branch(e.psi_error, self.previous_psi if choice == self.active else None, o.ridge_delta)
            u = chart_command(e.grad_l, e.grad_psi, e.rate, psi, o.gains, self.d)
            if u is not None:
                if self.active is not None and choice != self.active:
                    self.switches += 1
                self.active, self.recovering, self.previous_psi = choice, False, psi
                diag.mode, diag.active, diag.psi_error = "nf", choice, psi
        if u is None:  # outside every domain: move away from the parents through J⁻¹ (§4)
            dx, dy = recovery_direction([(p[0], p[1]) for p in parents])
            speed = o.recovery_speed
            u = (speed * dx, speed * dy / self.d)
            self.recovering, self.previous_psi = True, None
            diag.mode, diag.active = "recovery", None
            if self.active is not None:
                self.active = None
        v, w, factor = saturate(u[0], u[1], self.v_max, self.omega_max, o.saturation)
        diag.commanded, diag.saturation, diag.switches = u, factor, self.switches
        if self.band > 0.0 and diag.mode == "nf":
            error = goal_distance(parents, geometry) if point is None else math.hypot(*point)
            v, w = self._compensate(v, w, error, diag)
        else:  # no dead band, or recovering at its own speed: nothing to lift, no rest to keep
            self.resting, self.last_lift = False, None
        return v, w, diag

    def _compensate(self, v: float, w: float, error: float, diag: Diagnostics) -> tuple[float, float]:
        """Dead-band compensation (§11): lift a wanted command below the band by one factor λ ≥ 1,
        unless the follower is at rest. It comes to rest within ``rest_within`` (m) of its local
        goal, or within ``wake_beyond`` (m) when the law's faster wheel is below ``rest_share`` of
        the band or a lifted command reverses the previous one (the goal was crossed); it wakes
        beyond ``wake_beyond``. At rest the command is the law's own. ``error`` is the distance (m)
        from the goal."""
        o = self.options
        if self.resting:
            self.resting = not error > o.wake_beyond
        else:
            # the law's own faster wheel, as a share of the band: a weak command near the goal
            right, left = wheel_speeds(v, w, self.wheel_base)
            peak = max(abs(right), abs(left)) / self.band
            self.resting = error < o.rest_within or (error < o.wake_beyond and peak < o.rest_share)
        lv, lw, lift = (v, w, 1.0) if self.resting else lift_dead_band(v, w, self.wheel_base, self.lift_target)
        if lift > 1.0 and error < o.wake_beyond:
            pv, pw = self.last_lift or (0.0, 0.0)
            if pv * lv + self.d * self.d * pw * lw < 0.0:  # ṗ = (v, d ω) reversed: the goal was crossed
                self.resting, lv, lw, lift = True, v, w, 1.0
        self.last_lift = (lv, lw) if lift > 1.0 else None
        diag.resting, diag.lift = self.resting, lift
        if lift == 1.0:
            return v, w
        lv, lw, _ = saturate(lv, lw, self.v_max, self.omega_max, "scale")
        return lv, lw


#: the navigation functions of a follower with one parent, and with two, in the order the
#: switching of :meth:`FollowerController._choose` visits them (the batch's function index)
FUNCTIONS = {1: ("one",), 2: ("outside", "inside")}
#: the batch's ``active`` entry of a follower that has no active function (``active is None``)
NO_FUNCTION = -1


@dataclass
class BatchDiagnostics:
    """:class:`Diagnostics` of one follower over a batch of envs: ``(num_envs,)`` arrays (``V``:
    one per function of :data:`FUNCTIONS`; ``active``: index into them, :data:`NO_FUNCTION` for
    none; ``commanded``: ``(num_envs, 2)``), and ``command``, the float64 ``(v, ω)`` sent."""

    names: tuple[str, ...]
    recovery: np.ndarray  #: the mode is "recovery" (else "nf")
    active: np.ndarray
    V: np.ndarray  #: ``(n_functions, num_envs)``
    psi_error: np.ndarray
    commanded: np.ndarray
    saturation: np.ndarray
    lift: np.ndarray
    resting: np.ndarray
    switches: np.ndarray
    command: np.ndarray


class BatchFollowerController:
    """:class:`FollowerController` of one follower in every env of a batch, its state as
    ``(num_envs,)`` arrays; the twin of that reference, on the math of :mod:`baselines.nf_batch`.

    ``geometry`` is the follower's chart constants per row (:class:`~baselines.nf_batch.OneParentRows`
    or :class:`~baselines.nf_batch.TwoParentRows`): the formation's, repeated; with chart goals
    per call (``shape="leader"``, §12) :meth:`goal_geometry` builds each call's rows from them."""

    def __init__(
        self,
        geometry: OneParentRows | TwoParentRows,
        robot: RobotParams,
        options: NFOptions,
        first_parent_is_leader: bool = True,
    ) -> None:
        self.geometry = geometry
        self.two = isinstance(geometry, TwoParentRows)
        self.names = FUNCTIONS[2 if self.two else 1]
        self.n_env = len(geometry[0])
        _robot_constants(self, robot, options, first_parent_is_leader)
        n = self.n_env
        self.active = np.full(n, NO_FUNCTION, dtype=np.intp)
        self.recovering = np.zeros(n, dtype=bool)
        self.previous_psi = np.full(n, np.nan)  #: NaN: no previous ψ̃ (``None`` in the reference)
        self.switches = np.zeros(n, dtype=np.int64)
        self.resting = np.zeros(n, dtype=bool)
        self.last_lift = np.full((n, 2), np.nan)  #: NaN rows: no lifted command last step

    #: the switching state, one entry per row (what :meth:`reset` clears, :meth:`take` copies)
    STATE = ("active", "recovering", "previous_psi", "switches", "resting", "last_lift")

    def take(self, rows: np.ndarray) -> BatchFollowerController:
        """A controller of the rows ``rows`` (indices) alone: their chart constants and a copy of
        their state, to act on a subset of the batch; :meth:`put` writes its state back."""
        sub = copy.copy(self)
        sub.geometry = type(self.geometry)(*(x[rows] for x in self.geometry))
        sub.n_env = len(sub.geometry[0])
        for name in self.STATE:
            setattr(sub, name, getattr(self, name)[rows])
        return sub

    def put(self, rows: np.ndarray, sub: BatchFollowerController) -> None:
        """Write the state of ``sub`` (:meth:`take` of the same ``rows``) back into ``rows``."""
        for name in self.STATE:
            getattr(self, name)[rows] = getattr(sub, name)

    def reset(self, rows: np.ndarray) -> None:
        """:meth:`FollowerController.reset` of the envs ``rows`` (a ``(num_envs,)`` bool mask)."""
        self.active[rows] = NO_FUNCTION
        self.recovering[rows] = False
        self.previous_psi[rows] = np.nan
        self.switches[rows] = 0
        self.resting[rows] = False
        self.last_lift[rows] = np.nan

    def goal_geometry(
        self, parents: list[nfb.Parents], goal: tuple[np.ndarray, np.ndarray]
    ) -> tuple[OneParentRows | TwoParentRows, nfb.Pair]:
        """:meth:`FollowerController.goal_geometry` on every row: the chart constants for the chart
        goals ``goal = (l, ψ)`` (m, rad, ``(num_envs,)`` each) and the goal points (m, follower frame).

        One parent: ``l_des`` kept at least :func:`goal_floor` of the formation's constants. Two
        parents: the constants of §3 for the triangle of the parents and the goal point, magnified
        by the scaling (12); the formation's on the rows where those are infeasible."""
        l, psi = goal
        point = nfb.chart_goal_points(parents, l, psi)
        g = self.geometry
        if not self.two:
            return OneParentRows(np.maximum(l, goal_floor(g.a, g.l_des)), psi, g.a), point
        (ax, ay, _, _), (bx, by, _, _) = parents
        l10 = np.hypot(bx - ax, by - ay)
        if self.options.scaling:
            apart = l10 > GOAL_SCALING_MIN
            s = np.where(apart, g.l10des / np.where(apart, l10, 1.0), 1.0)
        else:
            s = np.ones_like(l10)
        px, py = point
        rows, feasible = nfb.two_parent_rows_of(
            (s * (px - ax), s * (py - ay)), (s * (px - bx), s * (py - by)), self.h, self.d,
            self.first_parent_is_leader, self.options.clearance, self.options.a_in,
        )
        return nfb.select_rows(feasible, rows, g), point

    def evaluate(
        self, parents: list[nfb.Parents], geometry: OneParentRows | TwoParentRows | None = None
    ) -> list[nfb.Evaluations]:
        """Every navigation function of the follower, in the order of ``self.names`` (``geometry``:
        this call's rows, :meth:`goal_geometry`; default the formation's)."""
        o = self.options
        g = self.geometry if geometry is None else geometry
        if self.two:
            (ax, ay, _, _), (bx, by, _, _) = parents
            return list(nfb.evaluate_two_parents(ax, ay, bx, by, g, o.gains, o.scaling, o.inside_rate))
        return [nfb.evaluate_one_parent(*parents[0], g, o.gains)]

    def _choose(self, evals: list[nfb.Evaluations]) -> np.ndarray:
        """The function index to act with per row, :data:`NO_FUNCTION` to recover (§3, §4; the
        reference's :meth:`FollowerController._choose`)."""
        V = np.stack([e.V for e in evals])
        margin = np.stack([e.margin for e in evals])
        usable = np.isfinite(V)
        rows = np.arange(self.n_env)
        active = self.active
        kept = active != NO_FUNCTION
        held = kept & usable[np.where(kept, active, 0), rows]
        # entering: any domain from a fresh start, else only one we are well inside
        need = np.where(self.recovering | kept, SWITCH_MARGIN, 0.0)
        eligible = usable & (margin >= need)
        entered = np.where(eligible.any(axis=0), np.argmin(np.where(eligible, V, math.inf), axis=0), NO_FUNCTION)
        # held: switch only to a function smaller by more than the hysteresis
        current = V[np.where(held, active, 0), rows]
        best = active.copy()
        for j in range(len(evals)):
            better = (j != active) & usable[j] & (margin[j] >= SWITCH_MARGIN) & (V[j] < current - SWITCH_HYSTERESIS)
            best = np.where(better, j, best)
        return np.where(held, best, entered)

    def command(
        self, parents: list[nfb.Parents], goal: tuple[np.ndarray, np.ndarray] | None = None
    ) -> BatchDiagnostics:
        """The reference's :meth:`FollowerController.command` on every row: the diagnostics, whose
        ``command`` is the ``(v, ω)`` (m/s, rad/s) to send; ``goal`` is this call's chart goals
        ``(l, ψ)`` per row (``shape="leader"``, §12), ``None`` the formation's."""
        o = self.options
        with np.errstate(all="ignore"):  # off-domain rows are computed, then not selected
            geometry, point = (self.geometry, None) if goal is None else self.goal_geometry(parents, goal)
            evals = self.evaluate(parents, geometry)
            choice = self._choose(evals)
            acting = choice != NO_FUNCTION
            pick = np.where(acting, choice, 0)

            def chosen(values: list[np.ndarray]) -> np.ndarray:
                return np.choose(pick, values)

            psi_wrapped = chosen([e.psi_error for e in evals])
            previous = np.where(choice == self.active, self.previous_psi, np.nan)
            psi = nfb.branch(psi_wrapped, previous, o.ridge_delta)
            e = nfb.Evaluations(
                V=chosen([e.V for e in evals]), psi_error=psi,
                grad_l=(chosen([e.grad_l[0] for e in evals]), chosen([e.grad_l[1] for e in evals])),
                grad_psi=(chosen([e.grad_psi[0] for e in evals]), chosen([e.grad_psi[1] for e in evals])),
                rate=chosen([e.rate for e in evals]), margin=chosen([e.margin for e in evals]),
            )
            v_nf, w_nf, solved = nfb.chart_command(e, psi, o.gains, self.d)
            nf = acting & solved
            self.switches += nf & (self.active != NO_FUNCTION) & (choice != self.active)
            # outside every domain: move away from the parents through J⁻¹ (§4)
            dx, dy = nfb.recovery_direction([(p[0], p[1]) for p in parents])
            speed = o.recovery_speed
            u_v = np.where(nf, v_nf, speed * dx)
            u_w = np.where(nf, w_nf, speed * dy / self.d)
            self.active = np.where(nf, choice, NO_FUNCTION)
            self.recovering = ~nf
            self.previous_psi = np.where(nf, psi, np.nan)
            v, w, factor = nfb.saturate(u_v, u_w, self.v_max, self.omega_max, o.saturation)
            lift = np.ones(self.n_env)
            if self.band > 0.0:
                v, w, lift = self._compensate(v, w, parents, nf, geometry, point)
            else:
                self.resting[:] = False
                self.last_lift[:] = np.nan
        return BatchDiagnostics(
            names=self.names, recovery=~nf, active=self.active.copy(), V=np.stack([e.V for e in evals]),
            psi_error=np.where(nf, psi, np.nan), commanded=np.stack((u_v, u_w), axis=-1), saturation=factor,
            lift=lift, resting=self.resting.copy(), switches=self.switches.copy(), command=np.stack((v, w), axis=-1),
        )

    def _compensate(
        self,
        v: np.ndarray,
        w: np.ndarray,
        parents: list[nfb.Parents],
        nf: np.ndarray,
        g: OneParentRows | TwoParentRows,
        point: nfb.Pair | None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`FollowerController._compensate` (§11) on the rows ``nf`` (a navigation function
        acts); recovering rows keep their command and neither rest nor remember a lift. The
        distance from the goal is ``|point|`` for per-call goals, else the local goal's of ``g``."""
        o = self.options
        if point is not None:
            error = np.hypot(*point)
        elif self.two:
            (ax, ay, _, _), (bx, by, _, _) = parents
            error = nfb.goal_distance_two(ax, ay, bx, by, g)
        else:
            error = nfb.goal_distance_one(*parents[0], g)
        right, left = nfb.wheel_speeds(v, w, self.wheel_base)  # the law's own faster wheel, in bands
        peak = np.maximum(np.abs(right), np.abs(left)) / self.band
        settle = (error < o.rest_within) | ((error < o.wake_beyond) & (peak < o.rest_share))
        resting = np.where(self.resting, ~(error > o.wake_beyond), settle)
        lv, lw, lift = nfb.lift_dead_band(v, w, self.wheel_base, self.lift_target)
        lv, lw, lift = np.where(resting, v, lv), np.where(resting, w, lw), np.where(resting, 1.0, lift)
        pv = np.nan_to_num(self.last_lift[:, 0], nan=0.0)
        pw = np.nan_to_num(self.last_lift[:, 1], nan=0.0)
        # ṗ = (v, d ω) reversed near the goal: the goal was crossed, come to rest
        crossed = (lift > 1.0) & (error < o.wake_beyond) & (pv * lv + self.d * self.d * pw * lw < 0.0)
        resting |= crossed
        lv, lw, lift = np.where(crossed, v, lv), np.where(crossed, w, lw), np.where(crossed, 1.0, lift)
        lifted = nf & (lift > 1.0)
        self.last_lift = np.where(lifted[:, None], np.stack((lv, lw), axis=-1), np.nan)
        self.resting = nf & resting
        sv, sw, _ = nfb.saturate(lv, lw, self.v_max, self.omega_max, "scale")
        return np.where(lifted, sv, v), np.where(lifted, sw, w), np.where(nf, lift, 1.0)


def follower_geometry(
    formation: FormationSpec, k: int, robot: RobotParams, options: NFOptions
) -> OneParentGeometry | TwoParentGeometry:
    """Chart constants of follower ``k`` for ``options``; ``ValueError`` naming the follower if infeasible."""
    parents = formation.parents(k)
    offsets = formation.desired_offsets(k)
    try:
        if len(parents) == 1:
            return one_parent_geometry(offsets[0], robot.body_radius, robot.d, parents[0] == LEADER, options.a1)
        return two_parent_geometry(
            offsets[0], offsets[1], robot.body_radius, robot.d, parents[0] == LEADER, options.clearance, options.a_in
        )
    except ValueError as err:
        raise ValueError(f"navigation functions for follower_{k}: {err}") from None


class NavigationFunctionPolicy:
    """The paper's controller for every follower: ``policy(obs) -> actions`` (see module docstring)."""

    label = "nf"

    def __init__(self, formation: FormationSpec, robot: RobotParams, shape: str = "parent", **options: Any) -> None:
        gains = {name: options.pop(name) for name in ("k1", "k2", "ka", "kb") if name in options}
        try:
            self.options = NFOptions(gains=Gains(**gains), **options)
        except TypeError as err:
            raise TypeError(f"NavigationFunctionPolicy: {err}") from None
        self.formation = formation
        self.robot = robot
        self.shape = check_shape(shape)  #: "leader": chart goals from the relayed leader frame (§12)
        self.agents = list(formation.agents)
        self.controllers = {
            agent: FollowerController(
                follower_geometry(formation, k, robot, self.options), robot, self.options,
                formation.parents(k)[0] == LEADER,
            )
            for k, agent in enumerate(self.agents, start=1)
        }
        self._n_parents = {agent: len(formation.parents(k)) for k, agent in enumerate(self.agents, start=1)}
        self.diagnostics: dict[str, Diagnostics] = {}
        self._batch_controllers: dict[str, BatchFollowerController] = {}
        #: per follower, what :meth:`batch` did at its last call
        self.batch_diagnostics: dict[str, BatchDiagnostics] = {}

    @classmethod
    def for_env(cls, env: Any, **options: Any) -> NavigationFunctionPolicy:
        """The policy for ``env`` (a ``leader_follower_v0`` or ``v1`` env, any wrapper), in the env's
        shape mode; with pose noise in the env, the ridge hysteresis defaults to 0.05 rad (§5)."""
        spec = env.unwrapped.spec
        if spec.pose_noise > 0 or spec.heading_noise > 0:
            options.setdefault("ridge_delta", 0.05)
        options.setdefault("shape", spec.shape)
        return cls(spec.formation, spec.robot, **options)

    def reset(self, seed: int | None = None) -> None:
        """Forget every follower's state (call with the env's reset)."""
        for controller in self.controllers.values():
            controller.reset()
        self.diagnostics = {}

    def __call__(self, observations: dict[str, np.ndarray], infos: dict | None = None) -> dict[str, np.ndarray]:
        """Actions of every observed follower; ``infos`` is not used (the law needs no privileged data).

        ``ValueError`` naming the follower for an agent the formation does not have, or an
        observation that is not 16 finite numbers or whose mask entries contradict the formation
        (:func:`baselines.observations.observed_parents`); nothing is changed then."""
        check_agents(self.agents, observations, "the navigation-function policy")
        n_parents, shape = self._n_parents, self.shape
        seen = {agent: observed_parents(agent, obs, n_parents[agent], shape) for agent, obs in observations.items()}
        goals = dict.fromkeys(seen)
        if self.shape == "leader":  # every observation checked before any state changes
            goals = {agent: chart_goal(seen[agent], observed_slot(agent, obs)) for agent, obs in observations.items()}
        actions = {}
        for agent, parents in seen.items():
            v, w, self.diagnostics[agent] = self.controllers[agent].command(parents, goals[agent])
            actions[agent] = np.array((v, w), dtype=np.float32)
        return actions

    def reset_batch(self) -> None:
        """Forget the switching state of :meth:`batch`: its next call starts every env afresh."""
        self._batch_controllers = {}
        self.batch_diagnostics = {}

    def batch(self, observations: Any, fresh: Any = None) -> np.ndarray:
        """``(v, ω)`` (m/s, rad/s, float32) of shape ``(num_envs, n_followers, 2)`` for the
        observations ``(num_envs, n_followers, m)`` of a batch of envs (the vector env's; follower
        ``k`` at index ``k − 1``): each row what :meth:`__call__` answers for that env, with one
        switching state per env and follower (:class:`BatchFollowerController`). ``fresh``:
        ``(num_envs,)`` bool, the envs whose episode starts with these observations (their state
        is cleared first); the first call, a batch of another size, or :meth:`reset_batch` starts
        every env afresh. ``batch_diagnostics[agent]`` holds each follower's
        :class:`BatchDiagnostics`. ``ValueError`` naming the env and follower for an observation
        the dict interface refuses; nothing is changed then."""
        obs = self._batch_observations(observations)
        n_env = obs.shape[0]
        controllers = self._batch_controllers
        start = self._fresh_rows(fresh, n_env)
        if not controllers or next(iter(controllers.values())).n_env != n_env:
            controllers = self._batch_controllers = {
                agent: BatchFollowerController(
                    self._rows(k, n_env), self.robot, self.options, self.formation.parents(k)[0] == LEADER
                )
                for k, agent in enumerate(self.agents, start=1)
            }
        elif start.any():
            for controller in controllers.values():
                controller.reset(start)
        actions = np.empty((n_env, len(self.agents), 2), dtype=np.float32)
        self.batch_diagnostics = {}
        for index, agent in enumerate(self.agents):
            parents = [
                tuple(obs[:, index, base + offset] for offset in (REF, REF + 1, HEADING, HEADING + 1))
                for base in SLOTS[: self._n_parents[agent]]
            ]
            goal = None
            if self.shape == "leader":  # this call's chart goals from the relayed leader frame (§12)
                goal = chart_goals(obs[:, index], self._n_parents[agent] == 2)
            diag = self.batch_diagnostics[agent] = controllers[agent].command(parents, goal)
            actions[:, index] = diag.command
        return actions

    def _rows(self, k: int, n_env: int) -> OneParentRows | TwoParentRows:
        """Follower ``k``'s chart constants on ``n_env`` rows: the formation's, repeated (with
        ``shape="leader"`` the base of :meth:`BatchFollowerController.goal_geometry`: its one-parent
        floor and its two-parent fallback)."""
        geometry = self.controllers[self.agents[k - 1]].geometry
        if isinstance(geometry, TwoParentGeometry):
            return two_parent_rows(geometry, n_env)
        return one_parent_rows(geometry, n_env)

    @staticmethod
    def _fresh_rows(fresh: Any, n_env: int) -> np.ndarray:
        """``fresh`` as a ``(num_envs,)`` bool mask (``None``: no env restarts)."""
        if fresh is None:
            return np.zeros(n_env, dtype=bool)
        start = np.asarray(fresh)
        if start.shape != (n_env,) or start.dtype.kind not in "biu":
            raise ValueError(
                f"fresh must be {n_env} booleans (one per env), got shape {start.shape} and dtype {start.dtype}"
            )
        return start.astype(bool)

    def _batch_observations(self, observations: Any) -> np.ndarray:
        """``(num_envs, n_followers, m)`` float64 observations, ``m`` a length of the policy's shape
        mode (``16 + 3 K`` in ``"parent"``, ``20 + 3 K`` in ``"leader"``: :func:`layout_of_size`);
        ``ValueError`` for another shape or dtype, and, naming the env and follower, for a row
        :func:`observed_parents` refuses (not finite, or masks contradicting the formation)."""
        obs = np.asarray(observations)
        n_fol = len(self.agents)
        start = neighbour_start(self.shape)
        expected_shape = f"(num_envs, {n_fol}, {start} + {NEIGHBOUR_SIZE} K)"
        if obs.dtype.kind not in "fiu" or obs.ndim != 3 or obs.shape[0] < 1 or obs.shape[1] != n_fol:
            raise ValueError(
                f"batch observations must be numeric of shape {expected_shape}, got shape {obs.shape} "
                f"and dtype {obs.dtype} (the policy's shape={self.shape!r})"
            )
        try:
            layout = layout_of_size(obs.shape[2])
        except ValueError:
            layout = None
        if layout is None or layout.shape != self.shape:
            found = "no layout" if layout is None else f"the layout of shape={layout.shape!r}"
            raise ValueError(
                f"batch observations must be numeric of shape {expected_shape}: the policy's shape={self.shape!r} "
                f"reads {start} + {NEIGHBOUR_SIZE} K entries per follower; got shape {obs.shape} ({found})"
            )
        obs = obs.astype(np.float64, copy=False)
        finite = np.isfinite(obs).all(axis=-1)
        masks = obs[:, :, [base + MASK for base in SLOTS]] > MASK_THRESHOLD
        expected = np.array([[slot < self._n_parents[a] for slot in range(len(SLOTS))] for a in self.agents])
        bad = ~finite | (masks != expected).any(axis=-1)
        if bad.any():
            i, k = np.argwhere(bad)[0]
            agent = self.agents[k]
            try:
                observed_parents(agent, obs[i, k], self._n_parents[agent], self.shape)
            except ValueError as err:
                raise ValueError(f"env {i}: {err}") from None
        return obs

    def act_from_poses(self, poses: Sequence[tuple[float, float, float]]) -> dict[str, np.ndarray]:
        """The same law fed from true poses instead of observations (for checks and the real robots;
        with ``shape="leader"`` the slots come from the poses too, as a host seeing every robot
        computes them)."""
        actions = {}
        for k, agent in enumerate(self.agents, start=1):
            parents = parents_from_poses(poses, self.formation, self.robot.d, k)
            goal = None
            if self.shape == "leader":
                goal = chart_goal(parents, slot_from_poses(poses, self.formation, self.robot.d, k))
            v, w, self.diagnostics[agent] = self.controllers[agent].command(parents, goal)
            actions[agent] = np.array((v, w), dtype=np.float32)
        return actions
