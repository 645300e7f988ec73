"""The paper's simulations (Figs. 12–14), run with the navigation-function controller.

:func:`run_paper` drives ``baselines.NavigationFunctionPolicy`` with its default
options (the paper's gains ``k1 = k2 = 3``, ``ka = 0.05``, ``kb = 0.02``,
``a1 = 2h + d = 0.14`` m) in the scenario of ``docs/navigation-function.md`` §10:

* the ``triangle`` formation (side 0.5 m), robots ``RobotParams.ideal(body_radius=0.05)``
  (``h = 0.05`` m, ``d = 0.04`` m, no motor lag, no dead band), ``dt = 0.05`` s;
* four scenarios: the Fig. 12 start (``init="paper_outside"``) and the Fig. 13 start
  (``init="paper_inside"``), each with the leader on a circle of radius 1 m at
  0.1 m/s and with the leader stopped;
* each in ``dynamics="kinematic"`` and ``dynamics="pymunk"``.

Contacts do not end an episode here (``terminate_on_collision=False``): every run
lasts the full number of steps and check (c) reports the closest approach.

Every step records the time (s), every pose (m, rad), the followers' desired
points (m), their local errors (m), the controller's diagnostics (mode, active
function, the value ``V`` of every function, switches) and each follower's
smallest centre distance to any robot (m). ``V = k1 f(l) + ½ k2 ψ̃²`` mixes the
chart's squared length (m²) and squared angle (rad²) weighted by the gains.

Outputs, in ``out_dir``:

* ``fig12_outside_<dynamics>.png``, ``fig13_inside_<dynamics>.png``: trajectories;
* ``fig14_errors_<dynamics>.png``: local formation error against time, both starts;
* ``leader_stopped_V_<dynamics>.png``: ``V`` of the active function and the error
  against time with the leader stopped;
* ``paper_table.md`` and ``paper_table.csv``: per scenario, dynamics and follower the
  final, peak and steady-state (mean over the last 20 s) error, the smallest centre
  distance, the number of function switches and the functions used; the checks of §10.

The checks (each PASS, FAIL, or SKIP when the run it needs was not made):

(a) leader stopped, kinematic: final error below 1e-6 m for both followers; the
    active function's ``V`` of each follower never rises by more than 1e-9 between
    steps in which its parents are at rest, except at a function switch (the
    guarantee of §3: with the Fig. 12 start follower 1 is still moving in the first
    second, and follower 2's ``V`` may rise meanwhile).
(b) leader on the circle: follower 1's steady-state error equals the analytic
    equilibrium of ``k1 l̃ (1 + ka/(l − a1)) = −v0 cos ψ10``,
    ``k2 ψ̃ = v0 sin ψ10 / l10 − ω0`` (:func:`lfs_equilibrium`) within 1e-3 m;
(c) no collision: every centre distance stays above ``2h = 0.1`` m;
(d) the error settles: over the last 20 s it varies by less than 1e-3 m.

Run it with ``formation-env reproduce-paper`` or ``python benchmarks/reproduce_paper.py``.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from baselines import NavigationFunctionPolicy
from baselines.nf_policy import NFOptions, follower_geometry
from formation_env.apps.options import EVERY_WORLD, add_world_option, chosen_worlds, int_option
from formation_env.apps.plotting import EpisodeRecord, EpisodeRecorder, new_figure, plot_errors, plot_trajectories
from formation_env.apps.rollout import ProgressBar, check_output_dir, clear_owned
from formation_env.formation import preset
from formation_env.leaders import LeaderChoice
from formation_env.recipe import Recipe
from formation_env.render import robot_colour
from formation_env.robot import RobotParams
from formation_env.worlds import WORLDS

#: the paper's body radius h (m); d = 0.04 m is the RobotParams default
PAPER_BODY_RADIUS = 0.05
#: control period (s)
PAPER_DT = 0.05
#: the leader's circle: speed (m/s) and radius (m)
PAPER_LEADER_SPEED = 0.1
PAPER_LEADER_RADIUS = 1.0
#: default episode length: 1200 steps of 0.05 s = 60 s
DEFAULT_STEPS = 1200
#: the worlds the reproduction runs by default: every registered one (the exact model first)
DYNAMICS = tuple(WORLDS)

#: the steady-state window: the last 20 s of a run
STEADY_WINDOW = 20.0
#: (a): final error bound with the leader stopped (m)
STOPPED_ERROR_TOL = 1e-6
#: (a): a parent that moved or turned less than this in a step counts as at rest (m, rad)
PARENT_REST_TOL = 1e-7
#: (a): largest rise of V between steps that counts as "never rises" (V's units)
V_RISE_TOL = 1e-9
#: (b): tolerance of the steady error against the analytic equilibrium (m)
EQUILIBRIUM_TOL = 1e-3
#: (d): largest variation of the error over the steady window (m)
SETTLE_TOL = 1e-3

#: readable names of the controller's functions
FUNCTION_NAMES = {"one": "V1", "outside": "V2out", "inside": "V2in", "recovery": "recovery"}


# --- scenarios -----------------------------------------------------------------------------
@dataclass(frozen=True)
class PaperScenario:
    """One of the paper's runs: a start (``init``) and a leader (``"circle"`` or ``"stop"``)."""

    name: str
    init: str
    leader: str
    title: str

    def recipe(self, dynamics: str, steps: int) -> Recipe:
        """The :class:`~formation_env.recipe.Recipe` of this run: the triangle, the paper's robot
        and leader, ``steps`` steps of :data:`PAPER_DT` in ``dynamics``, contacts not ending it."""
        return Recipe(formation="triangle", leader=paper_leader_choice(self.leader), init=self.init,
                      robot=paper_robot(), world=dynamics, dt=PAPER_DT, max_cycles=steps,
                      terminate_on_collision=False)


SCENARIOS: tuple[PaperScenario, ...] = (
    PaperScenario(
        "outside", "paper_outside", "circle", "Fig. 12 start (follower 2 outside first), leader on the circle"
    ),
    PaperScenario(
        "inside", "paper_inside", "circle", "Fig. 13 start (follower 2 through the gap), leader on the circle"
    ),
    PaperScenario("outside_stop", "paper_outside", "stop", "Fig. 12 start, leader stopped"),
    PaperScenario("inside_stop", "paper_inside", "stop", "Fig. 13 start, leader stopped"),
)
SCENARIO_BY_NAME = {s.name: s for s in SCENARIOS}


def paper_robot() -> RobotParams:
    """The paper's unicycle: ``h = 0.05`` m, ``d = 0.04`` m, no motor lag or dead band."""
    return RobotParams.ideal(body_radius=PAPER_BODY_RADIUS)


#: the paper's leaders: configurations of :data:`formation_env.leaders.LEADERS`
PAPER_LEADERS: dict[str, LeaderChoice] = {
    "circle": LeaderChoice("circle", {"v": PAPER_LEADER_SPEED, "radius": PAPER_LEADER_RADIUS},
                           "circle R = 1 m at 0.1 m/s"),
    "stop": LeaderChoice("stop", {}, "stopped"),
}


def paper_leader_choice(kind: str) -> LeaderChoice:
    """The leader configuration of a scenario: ``"circle"`` (R = 1 m at 0.1 m/s) or ``"stop"``."""
    if not isinstance(kind, str) or kind not in PAPER_LEADERS:
        raise ValueError(f"leader must be one of {list(PAPER_LEADERS)}, got {kind!r}")
    return PAPER_LEADERS[kind]


def paper_leader(kind: str) -> Any:
    """A fresh leader program of a scenario (see :func:`paper_leader_choice`)."""
    return paper_leader_choice(kind).build()


def make_paper_env(scenario: PaperScenario, dynamics: str, steps: int) -> Any:
    """The ``leader_follower_v0`` parallel env of ``scenario`` in ``dynamics``, ``steps`` long."""

    return scenario.recipe(dynamics, steps).make_env()


# --- one run -------------------------------------------------------------------------------
@dataclass(eq=False)
class PaperRun:
    """One recorded run; ``T`` samples (the start and after every step), ``n`` followers.

    * ``record`` — poses, desired points and errors (:class:`~formation_env.apps.plotting.EpisodeRecord`, SI);
    * ``min_distance`` — ``(T, n)`` each follower's smallest centre distance to any robot (m);
    * ``V`` — ``(T, n)`` value of the active function (NaN while recovering);
    * ``V_functions`` — per follower, every function's value by name, each ``(T,)`` (inf off its domain);
    * ``active`` — per follower, ``T`` names: ``"one"``, ``"outside"``, ``"inside"`` or ``"recovery"``;
    * ``switches`` — ``(T, n)`` function switches since the start.

    The diagnostics of sample ``i`` are the controller's at the state of sample ``i``
    (the last one is evaluated at the final state and not acted on).
    """

    scenario: PaperScenario
    dynamics: str
    record: EpisodeRecord
    min_distance: np.ndarray
    V: np.ndarray
    V_functions: list[dict[str, np.ndarray]]
    active: list[list[str]]
    switches: np.ndarray
    agents: tuple[str, ...]
    body_radius: float
    leader_input: tuple[float, float] = (0.0, 0.0)
    steps: int = 0

    @property
    def key(self) -> tuple[str, str]:
        return self.scenario.name, self.dynamics

    @property
    def t(self) -> np.ndarray:
        return self.record.t

    @property
    def error(self) -> np.ndarray:
        """``(T, n)`` local formation errors (m)."""
        return self.record.local_error

    def steady_mask(self, window: float = STEADY_WINDOW) -> np.ndarray:
        """Samples in the last ``window`` seconds (all of them if the run is shorter)."""
        return self.t >= self.t[-1] - window - 1e-9

    def steady_error(self, k: int, window: float = STEADY_WINDOW) -> float:
        """Mean error of follower ``k`` (1-based) over the last ``window`` seconds (m)."""
        return float(self.error[self.steady_mask(window), k - 1].mean())

    def settle_range(self, k: int, window: float = STEADY_WINDOW) -> float:
        """Max − min of follower ``k``'s error over the last ``window`` seconds (m)."""
        e = self.error[self.steady_mask(window), k - 1]
        return float(e.max() - e.min())

    def parents_at_rest(self, k: int) -> np.ndarray:
        """``(T − 1,)``: between samples ``i − 1`` and ``i`` no parent of follower ``k`` moved its
        reference point or turned by more than :data:`PARENT_REST_TOL` (m, rad)."""
        refs = self.record.reference_points()
        parents = list(self.record.parents[k - 1])
        moved = np.linalg.norm(np.diff(refs[:, parents, :], axis=0), axis=2).max(axis=1)
        turned = np.abs(np.diff(self.record.poses[:, parents, 2], axis=0)).max(axis=1)
        return (moved < PARENT_REST_TOL) & (turned < PARENT_REST_TOL)

    def max_V_rise(self, k: int) -> float:
        """Largest increase of follower ``k``'s active ``V`` between consecutive samples with
        the same active function while its parents are at rest (the guarantee of ``docs/navigation-function.md`` §3);
        ``-inf`` if there is no such pair."""
        names = self.active[k - 1]
        v = self.V[:, k - 1]
        same = np.array(
            [names[i] == names[i - 1] and names[i] != "recovery" for i in range(1, len(names))], dtype=bool
        )
        same &= self.parents_at_rest(k)
        if not same.any():
            return -math.inf
        return float(np.max(np.diff(v)[same]))

    def functions_used(self, k: int) -> list[str]:
        """The functions follower ``k`` acted with, in order of first use (``"recovery"`` included)."""
        seen: list[str] = []
        for name in self.active[k - 1]:
            if name not in seen:
                seen.append(name)
        return seen


def run_scenario(
    scenario: PaperScenario,
    dynamics: str,
    steps: int = DEFAULT_STEPS,
    on_step: Callable[[], None] | None = None,
) -> PaperRun:
    """Run ``scenario`` in ``dynamics`` for ``steps`` steps with the default navigation-function
    policy, recording every step; ``on_step`` is called after each step (progress)."""

    env = make_paper_env(scenario, dynamics, steps)
    base = env.unwrapped
    spec = base.spec
    agents = tuple(env.possible_agents)
    policy = NavigationFunctionPolicy.for_env(env)
    recorder = EpisodeRecorder(
        [spec.formation.parents(k) for k in range(1, spec.formation.n_robots)], spec.robot.d, spec.robot.body_radius
    )
    min_distance: list[list[float]] = []
    v_active: list[list[float]] = []
    v_functions: list[dict[str, list[float]]] = [{} for _ in agents]
    active: list[list[str]] = [[] for _ in agents]
    switches: list[list[int]] = []

    def sample(infos: dict) -> None:
        recorder.append(
            base.cycle * spec.dt,
            base.poses(),
            base.desired_points(),
            [infos[a]["local_error"] for a in agents],
            [infos[a]["global_error"] for a in agents],
        )
        min_distance.append([infos[a]["min_center_distance"] for a in agents])

    def diagnose() -> None:
        row_v, row_s = [], []
        for k, agent in enumerate(agents):
            diag = policy.diagnostics[agent]
            name = diag.active if diag.mode == "nf" and diag.active is not None else "recovery"
            active[k].append(name)
            row_v.append(diag.V[name] if name in diag.V else math.nan)
            row_s.append(diag.switches)
            for fname, value in diag.V.items():
                v_functions[k].setdefault(fname, []).append(value)
        v_active.append(row_v)
        switches.append(row_s)

    policy.reset()
    obs, infos = env.reset(seed=0)
    sample(infos)
    done = 0
    while env.agents:
        actions = policy(obs)
        diagnose()
        obs, _, _, _, infos = env.step(actions)
        sample(infos)
        done += 1
        if on_step is not None:
            on_step()
    policy(obs)  # diagnostics of the final state; the command is not applied
    diagnose()
    env.close()
    leader = spec.leader
    u0 = (float(getattr(leader, "v", 0.0)), float(getattr(leader, "omega", 0.0)))
    return PaperRun(
        scenario=scenario,
        dynamics=dynamics,
        record=recorder.to_record(),
        min_distance=np.array(min_distance, dtype=float),
        V=np.array(v_active, dtype=float),
        V_functions=[{name: np.array(vals, dtype=float) for name, vals in f.items()} for f in v_functions],
        active=active,
        switches=np.array(switches, dtype=int),
        agents=agents,
        body_radius=spec.robot.body_radius,
        leader_input=u0,
        steps=done,
    )


# --- the analytic equilibrium of follower 1 ------------------------------------------------
@dataclass(frozen=True)
class Equilibrium:
    """Follower 1's LFS equilibrium on the chart (``l`` m, ``ψ`` rad) and its distance from
    the desired point (m); ``residuals`` of the two equations at the solution."""

    l: float
    psi: float
    l_des: float
    psi_des: float
    error: float
    residuals: tuple[float, float]
    iterations: int


def equilibrium_residuals(
    l: float,
    psi: float,
    l_des: float,
    psi_des: float,
    a1: float,
    v0: float,
    omega0: float,
    k1: float = 3.0,
    k2: float = 3.0,
    ka: float = 0.05,
) -> tuple[float, float]:
    """``(k1 l̃ (1 + ka/(l − a1)) + v0 cos ψ,  k2 ψ̃ − v0 sin ψ / l + ω0)``: zero at the equilibrium."""
    r1 = k1 * (l - l_des) * (1.0 + ka / (l - a1)) + v0 * math.cos(psi)
    r2 = k2 * (psi - psi_des) - v0 * math.sin(psi) / l + omega0
    return r1, r2


def lfs_equilibrium(
    l_des: float,
    psi_des: float,
    a1: float,
    v0: float,
    omega0: float,
    k1: float = 3.0,
    k2: float = 3.0,
    ka: float = 0.05,
    tol: float = 1e-14,
    max_iter: int = 50,
) -> Equilibrium:
    """Solve ``k1 l̃ (1 + ka/(l − a1)) = −v0 cos ψ`` and ``k2 ψ̃ = v0 sin ψ / l − ω0`` for the chart
    position ``(l, ψ)`` of follower 1 (one parent, the leader moving at ``(v0, ω0)`` m/s, rad/s)
    by Newton's method from ``(l_des, ψ_des)``, with ``l̃ = l − l_des``, ``ψ̃ = ψ − ψ_des``.

    The steady formation error is the distance between the points at ``(l, ψ)`` and
    ``(l_des, ψ_des)``: ``sqrt(l² + l_des² − 2 l l_des cos ψ̃)`` (m). Raises ``ValueError``
    if the iteration does not converge or leaves the barrier's domain ``l > a1``.
    """
    l, psi = float(l_des), float(psi_des)
    iterations = 0
    while True:
        if iterations == max_iter:
            raise ValueError(f"the equilibrium did not converge in {max_iter} iterations")
        iterations += 1
        r1, r2 = equilibrium_residuals(l, psi, l_des, psi_des, a1, v0, omega0, k1, k2, ka)
        g = l - a1
        j11 = k1 * ((1.0 + ka / g) - (l - l_des) * ka / (g * g))
        j12 = -v0 * math.sin(psi)
        j21 = v0 * math.sin(psi) / (l * l)
        j22 = k2 - v0 * math.cos(psi) / l
        det = j11 * j22 - j12 * j21
        if det == 0.0 or not math.isfinite(det):
            raise ValueError("the equilibrium equations are singular at the current iterate")
        dl = (j22 * r1 - j12 * r2) / det
        dpsi = (-j21 * r1 + j11 * r2) / det
        l, psi = l - dl, psi - dpsi
        if not l > a1:
            raise ValueError(f"the Newton iteration left the barrier's domain (l = {l:.6g} m ≤ a1 = {a1:.6g} m)")
        if abs(dl) < tol and abs(dpsi) < tol:
            break
    residuals = equilibrium_residuals(l, psi, l_des, psi_des, a1, v0, omega0, k1, k2, ka)
    error = math.sqrt(max(0.0, l * l + l_des * l_des - 2.0 * l * l_des * math.cos(psi - psi_des)))
    return Equilibrium(l, psi, l_des, psi_des, error, residuals, iterations)


def paper_equilibrium() -> Equilibrium:
    """Follower 1's equilibrium for the paper's numbers, constants taken from the controller."""

    options = NFOptions()
    geometry = follower_geometry(preset("triangle"), 1, paper_robot(), options)
    g = options.gains
    omega0 = PAPER_LEADER_SPEED / PAPER_LEADER_RADIUS
    return lfs_equilibrium(geometry.l_des, geometry.psi_des, geometry.a, PAPER_LEADER_SPEED, omega0, g.k1, g.k2, g.ka)


# --- table rows and checks -----------------------------------------------------------------
@dataclass(frozen=True)
class Row:
    """One line of the table: one follower in one run (lengths in m)."""

    scenario: str
    start: str
    leader: str
    dynamics: str
    follower: str
    final_error: float
    peak_error: float
    steady_error: float
    settle_range: float
    min_distance: float
    switches: int
    functions: str
    max_V_rise: float


COLUMNS = (
    ("scenario", "scenario"),
    ("start", "start"),
    ("leader", "leader"),
    ("dynamics", "dynamics"),
    ("follower", "follower"),
    ("final_error", "final error (m)"),
    ("peak_error", "peak error (m)"),
    ("steady_error", "steady error, last 20 s mean (m)"),
    ("settle_range", "last 20 s range (m)"),
    ("min_distance", "min centre distance (m)"),
    ("switches", "switches"),
    ("functions", "functions used"),
    ("max_V_rise", "max V rise between steps"),
)


def rows_of(run: PaperRun) -> list[Row]:
    """The table rows of ``run``, one per follower."""
    out = []
    for k, agent in enumerate(run.agents, start=1):
        e = run.error[:, k - 1]
        out.append(
            Row(
                scenario=run.scenario.name,
                start=run.scenario.init,
                leader=run.scenario.leader,
                dynamics=run.dynamics,
                follower=agent,
                final_error=float(e[-1]),
                peak_error=float(e.max()),
                steady_error=run.steady_error(k),
                settle_range=run.settle_range(k),
                min_distance=float(run.min_distance[:, k - 1].min()),
                switches=int(run.switches[-1, k - 1]),
                functions="+".join(FUNCTION_NAMES.get(n, n) for n in run.functions_used(k)),
                max_V_rise=run.max_V_rise(k),
            )
        )
    return out


@dataclass(frozen=True)
class Check:
    """One check of §10: ``status`` is ``"PASS"``, ``"FAIL"`` or ``"SKIP"``."""

    label: str  #: "a", "b", "c" or "d"
    name: str
    status: str
    measured: str
    criterion: str

    @property
    def passed(self) -> bool:
        return self.status == "PASS"

    def line(self) -> str:
        return f"{self.status:4s}  ({self.label}) {self.name}: {self.measured}  [{self.criterion}]"


def _status(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def _skip(label: str, name: str, criterion: str) -> Check:
    return Check(label, name, "SKIP", "not run", criterion)


def check_leader_stopped(runs: dict[tuple[str, str], PaperRun]) -> list[Check]:
    """(a): kinematic leader-stopped runs: final errors < 1e-6 m; V never rises except at switches."""
    checks = []
    for name in ("outside_stop", "inside_stop"):
        run = runs.get((name, "kinematic"))
        crit_e = f"every follower's final error < {STOPPED_ERROR_TOL:g} m"
        crit_v = (
            f"active V rises by ≤ {V_RISE_TOL:g} between steps in which the follower's parents are at "
            f"rest (moved < {PARENT_REST_TOL:g} m), except at a switch"
        )
        if run is None:
            checks += [
                _skip("a", f"{name}, kinematic: error → 0", crit_e),
                _skip("a", f"{name}, kinematic: V never rises", crit_v),
            ]
            continue
        finals = [float(run.error[-1, k]) for k in range(len(run.agents))]
        rises = [run.max_V_rise(k) for k in range(1, len(run.agents) + 1)]
        checks.append(
            Check(
                "a",
                f"{name}, kinematic: error → 0",
                _status(all(e < STOPPED_ERROR_TOL for e in finals)),
                ", ".join(f"{a} {e:.3g} m" for a, e in zip(run.agents, finals)),
                crit_e,
            )
        )
        checks.append(
            Check(
                "a",
                f"{name}, kinematic: V never rises",
                _status(all(r <= V_RISE_TOL for r in rises)),
                ", ".join(f"{a} max rise {r:.3g}" for a, r in zip(run.agents, rises)),
                crit_v,
            )
        )
    return checks


def check_equilibrium(runs: dict[tuple[str, str], PaperRun], equilibrium: Equilibrium) -> list[Check]:
    """(b): follower 1's steady error in every circle run equals the analytic equilibrium's."""
    checks = []
    crit = f"|steady − analytic {equilibrium.error:.5f} m| < {EQUILIBRIUM_TOL:g} m"
    for (name, dynamics), run in runs.items():
        if run.scenario.leader != "circle":
            continue
        steady = run.steady_error(1)
        diff = abs(steady - equilibrium.error)
        checks.append(
            Check(
                "b",
                f"{name}, {dynamics}: follower_1 steady error",
                _status(diff < EQUILIBRIUM_TOL),
                f"{steady:.5f} m (off by {diff:.2g} m)",
                crit,
            )
        )
    if not checks:
        checks.append(_skip("b", "leader on the circle: follower_1 steady error", crit))
    return checks


def check_no_collision(runs: dict[tuple[str, str], PaperRun]) -> list[Check]:
    """(c): every centre distance above ``2h`` in every run."""
    checks = []
    for (name, dynamics), run in runs.items():
        two_h = 2.0 * run.body_radius
        closest = float(run.min_distance.min())
        checks.append(
            Check(
                "c",
                f"{name}, {dynamics}: no collision",
                _status(closest > two_h),
                f"min centre distance {closest:.4f} m",
                f"> 2h = {two_h:g} m",
            )
        )
    return checks


def check_settled(runs: dict[tuple[str, str], PaperRun]) -> list[Check]:
    """(d): every follower's error varies by less than 1e-3 m over the last 20 s of every run."""
    checks = []
    for (name, dynamics), run in runs.items():
        ranges = [run.settle_range(k) for k in range(1, len(run.agents) + 1)]
        checks.append(
            Check(
                "d",
                f"{name}, {dynamics}: error settles",
                _status(max(ranges) < SETTLE_TOL),
                ", ".join(f"{a} range {r:.2g} m" for a, r in zip(run.agents, ranges)),
                f"last {STEADY_WINDOW:g} s vary by < {SETTLE_TOL:g} m",
            )
        )
    return checks


def evaluate_checks(runs: dict[tuple[str, str], PaperRun], equilibrium: Equilibrium | None = None) -> list[Check]:
    """All checks (a)–(d) on ``runs`` (keyed by ``(scenario name, dynamics)``)."""
    equilibrium = paper_equilibrium() if equilibrium is None else equilibrium
    return (
        check_leader_stopped(runs)
        + check_equilibrium(runs, equilibrium)
        + check_no_collision(runs)
        + check_settled(runs)
    )


# --- the table -----------------------------------------------------------------------------
def _cell(value: Any) -> str:
    if isinstance(value, float):
        if value == -math.inf:
            return "—"
        return f"{value:.4g}"
    return str(value)


def rows_markdown(rows: Sequence[Row], equilibrium: Equilibrium, steps: int) -> str:
    """The table of rows as markdown, with the scenario's constants and the analytic equilibrium."""
    heads = [head for _, head in COLUMNS]
    text = ("scenario", "start", "leader", "dynamics", "follower", "functions")
    lines = [
        "# The paper's scenarios with the navigation-function controller",
        "",
        f"Triangle formation (side 0.5 m), h = {PAPER_BODY_RADIUS} m, d = {paper_robot().d} m, ideal drive, "
        f"dt = {PAPER_DT} s, {steps} steps ({steps * PAPER_DT:g} s); gains k1 = k2 = 3, ka = 0.05, kb = 0.02, "
        f"a1 = 2h + d. Leader: circle R = {PAPER_LEADER_RADIUS} m at {PAPER_LEADER_SPEED} m/s, or stopped. "
        "Errors are local formation errors (m); min centre distance is to any robot (m); "
        "V is the active navigation function's value (k1·m² + k2·rad² terms), its largest rise "
        "taken between steps without a switch.",
        "",
        "| " + " | ".join(heads) + " |",
        "|" + "|".join("---" if name in text else "---:" for name, _ in COLUMNS) + "|",
    ]
    for row in rows:
        lines.append("| " + " | ".join(_cell(getattr(row, name)) for name, _ in COLUMNS) + " |")
    lines += [
        "",
        f"Analytic equilibrium of follower 1 on the circle: l10 = {equilibrium.l:.6f} m, "
        f"ψ10 = {equilibrium.psi:.6f} rad (desired {equilibrium.l_des:.6f} m, {equilibrium.psi_des:.6f} rad), "
        f"steady error {equilibrium.error:.6f} m.",
    ]
    return "\n".join(lines)


def checks_markdown(checks: Sequence[Check]) -> str:
    """The checks as a markdown list with the summary line."""
    lines = ["## Checks (docs/navigation-function.md §10)", ""]
    lines += [f"- **{c.status}** ({c.label}) {c.name}: {c.measured} [{c.criterion}]" for c in checks]
    lines += ["", summary_line(checks)]
    return "\n".join(lines)


def table_markdown(rows: Sequence[Row], checks: Sequence[Check], equilibrium: Equilibrium, steps: int) -> str:
    """The file ``paper_table.md``: the table, the equilibrium and the checks."""
    return rows_markdown(rows, equilibrium, steps) + "\n\n" + checks_markdown(checks) + "\n"


def write_csv(rows: Sequence[Row], path: Path) -> Path:
    """The rows as CSV (header = field names; lengths in m)."""
    with open(path, "w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow([name for name, _ in COLUMNS])
        for row in rows:
            writer.writerow([repr(v) if isinstance(v, float) else v for v in (getattr(row, n) for n, _ in COLUMNS)])
    return path


def summary_line(checks: Sequence[Check]) -> str:
    counts = {s: sum(c.status == s for c in checks) for s in ("PASS", "FAIL", "SKIP")}
    verdict = "all checks pass" if counts["FAIL"] == 0 and counts["SKIP"] == 0 else (
        "SOME CHECKS FAIL" if counts["FAIL"] else "no check fails (some skipped)"
    )
    return f"{counts['PASS']} passed, {counts['FAIL']} failed, {counts['SKIP']} skipped: {verdict}"


# --- figures -------------------------------------------------------------------------------
def _slice(record: EpisodeRecord, stop: int) -> EpisodeRecord:
    return EpisodeRecord(
        t=record.t[:stop],
        poses=record.poses[:stop],
        desired=record.desired[:stop],
        local_error=record.local_error[:stop],
        global_error=record.global_error[:stop],
        parents=record.parents,
        d=record.d,
        body_radius=record.body_radius,
    )


#: the trajectory figures' left panel shows the first seconds, the transient
TRANSIENT = 15.0

_START_TEXT = {
    "paper_outside": "c1 = (−0.8, 0.15) m, θ1 = 0; c2 = (−0.9, −0.7) m, θ2 = 0.3 rad",
    "paper_inside": "p1 = p1des, θ1 = 0; p2 = (−0.30, 0.45) m, θ2 = 0",
}


def plot_start(run: PaperRun, path: Path) -> Path:
    """Trajectories of one run (Fig. 12 or 13): the transient on the left, the whole run on the right."""

    figure = new_figure((13.0, 6.2))
    record = run.record
    stop = int(np.searchsorted(record.t, TRANSIENT, side="right"))
    left, right = figure.subplots(1, 2)
    plot_trajectories(_slice(record, max(2, stop)), left, snapshots=4)
    left.set_title(f"first {min(TRANSIENT, float(record.t[-1])):g} s")
    plot_trajectories(record, right, snapshots=6)
    right.set_title(f"whole run, {float(record.t[-1]):g} s")
    leader = f" R = {PAPER_LEADER_RADIUS:g} m at {PAPER_LEADER_SPEED:g} m/s" if run.scenario.leader == "circle" else ""
    figure.suptitle(
        f"{run.scenario.title}{leader}, {run.dynamics} dynamics\nstart: {_START_TEXT.get(run.scenario.init, '')}; "
        "robots drawn at the times marked, + = leader-anchored desired output points",
        fontsize="medium",
    )
    figure.savefig(path, dpi=110)
    return path


def plot_error_figure(runs: Sequence[PaperRun], path: Path, equilibrium: Equilibrium, dynamics: str) -> Path:
    """Fig. 14: local formation error against time for both followers, one panel per start."""

    figure = new_figure((12.0, 7.0))
    axes = figure.subplots(2, len(runs), sharex=True, squeeze=False)
    top_limit = 1.05 * max(float(run.error.max()) for run in runs)
    for col, run in enumerate(runs):
        for row, log in enumerate((False, True)):
            ax = axes[row, col]
            plot_errors(run.record, ax, kind="local", log=log)
            ax.axhline(
                equilibrium.error, color="0.3", lw=0.9, ls=":",
                label=f"analytic steady error of follower 1: {equilibrium.error:.4f} m",
            )
            if not log:
                ax.set_ylim(0.0, top_limit)
                ax.set_xlabel("")
                ax.set_title(run.scenario.title, fontsize="medium")
            else:
                ax.set_ylabel("local formation error (m, log)")
            ax.legend(loc="upper right", fontsize="small", framealpha=0.85)
    figure.suptitle(
        f"Fig. 14: formation error against time, leader on the circle, {dynamics} dynamics "
        "(top: linear scale, bottom: log scale)",
        fontsize="medium",
    )
    figure.savefig(path, dpi=110)
    return path


def plot_V_figure(runs: Sequence[PaperRun], path: Path, dynamics: str) -> Path:
    """Leader stopped: V of the active function (top) and the local error (bottom) against time,
    log scales, switches marked."""
    figure = new_figure((12.0, 7.0))
    axes = figure.subplots(2, len(runs), sharex=True, squeeze=False)
    for col, run in enumerate(runs):
        top, bottom = axes[0, col], axes[1, col]
        for k in range(1, len(run.agents) + 1):
            colour = tuple(c / 255.0 for c in robot_colour(k))
            label = f"follower {k} ({'+'.join(FUNCTION_NAMES.get(n, n) for n in run.functions_used(k))})"
            top.plot(run.t, run.V[:, k - 1], color=colour, lw=1.4, label=label)
            bottom.plot(run.t, run.error[:, k - 1], color=colour, lw=1.4, label=f"follower {k}")
            rising = np.nonzero(
                (np.diff(run.V[:, k - 1]) > V_RISE_TOL)
                & np.array([a == b for a, b in zip(run.active[k - 1][1:], run.active[k - 1][:-1])])
            )[0]
            if rising.size:
                top.plot(
                    run.t[rising + 1], run.V[rising + 1, k - 1], "x", color="black", ms=5,
                    label=f"follower {k}: V rose (> {V_RISE_TOL:g}), its parents moving",
                )
                _rise_inset(top, run, k, rising)
            jumps = np.nonzero(np.diff(run.switches[:, k - 1]) > 0)[0]
            for n, i in enumerate(jumps):
                top.axvline(run.t[i + 1], color=colour, lw=0.8, ls="--",
                            label=f"follower {k} switches" if n == 0 else None)
        top.plot(run.t, run.V.sum(axis=1), color="0.2", lw=1.0, ls=":", label="sum over the followers")
        for ax in (top, bottom):
            ax.set_yscale("log", nonpositive="clip")
            ax.grid(True, which="major", color="0.9", lw=0.6)
            ax.legend(loc="upper right", fontsize="small", framealpha=0.85)
        top.set_title(run.scenario.title)
        top.set_ylabel("V of the active function")
        bottom.set_ylabel("local formation error (m)")
        bottom.set_xlabel("time (s)")
    figure.suptitle(
        f"Leader stopped, {dynamics} dynamics: V of the active function and the error against time "
        "(floor: round-off of the float32 observations)",
        fontsize="medium",
    )
    figure.savefig(path, dpi=110)
    return path


def _rise_inset(ax: Any, run: PaperRun, k: int, rising: np.ndarray) -> None:
    """A linear-scale zoom on the samples where follower ``k``'s V rose."""
    last = int(min(len(run.t) - 1, rising.max() + 1 + max(4, 2 * (rising.max() - rising.min() + 1))))
    first = int(max(0, rising.min() - 4))
    inset = ax.inset_axes([0.3, 0.3, 0.3, 0.3])
    span = slice(first, last + 1)
    inset.plot(run.t[span], run.V[span, k - 1], ".-", color=tuple(c / 255.0 for c in robot_colour(k)), lw=1.0, ms=3)
    inset.plot(run.t[rising + 1], run.V[rising + 1, k - 1], "x", color="black", ms=5)
    inset.set_title(f"zoom, linear: follower {k}, V against time (s)", fontsize="x-small", pad=2)
    inset.tick_params(labelsize="x-small")
    inset.grid(True, color="0.9", lw=0.6)


def make_figures(runs: dict[tuple[str, str], PaperRun], out_dir: Path, equilibrium: Equilibrium) -> list[Path]:
    """Every figure for the runs present; returns the paths written."""
    paths = []
    dynamics_present = list(dict.fromkeys(d for _, d in runs))
    for dyn in dynamics_present:
        if ("outside", dyn) in runs:
            paths.append(plot_start(runs["outside", dyn], out_dir / f"fig12_outside_{dyn}.png"))
        if ("inside", dyn) in runs:
            paths.append(plot_start(runs["inside", dyn], out_dir / f"fig13_inside_{dyn}.png"))
        circle = [runs[name, dyn] for name in ("outside", "inside") if (name, dyn) in runs]
        if circle:
            paths.append(plot_error_figure(circle, out_dir / f"fig14_errors_{dyn}.png", equilibrium, dyn))
        stopped = [runs[name, dyn] for name in ("outside_stop", "inside_stop") if (name, dyn) in runs]
        if stopped:
            paths.append(plot_V_figure(stopped, out_dir / f"leader_stopped_V_{dyn}.png", dyn))
    return paths


# --- the whole reproduction ----------------------------------------------------------------
@dataclass
class PaperReport:
    """What :func:`run_paper` did: table rows, checks, files written, the runs, wall time (s)."""

    rows: list[Row]
    checks: list[Check]
    figures: list[Path]
    table_md: Path
    table_csv: Path
    equilibrium: Equilibrium
    runs: dict[tuple[str, str], PaperRun] = field(repr=False)
    steps: int
    elapsed: float
    #: files of an earlier run deleted from the output folder before this one wrote there
    cleared: list[Path] = field(default_factory=list)

    @property
    def all_passed(self) -> bool:
        return all(c.passed for c in self.checks)

    @property
    def markdown(self) -> str:
        return table_markdown(self.rows, self.checks, self.equilibrium, self.steps)


def run_paper(
    out_dir: str | Path = "paper_results",
    dynamics: Sequence[str] = DYNAMICS,
    steps: int = DEFAULT_STEPS,
    progress: bool = True,
    scenarios: Sequence[PaperScenario] = SCENARIOS,
) -> PaperReport:
    """Run every scenario in every ``dynamics`` for ``steps`` steps of 0.05 s, write the figures
    and ``paper_table.md`` / ``paper_table.csv`` to ``out_dir`` (created), and return the report."""

    if isinstance(dynamics, str):
        dynamics = (dynamics,)
    for dyn in dynamics:
        if not isinstance(dyn, str) or dyn not in WORLDS:
            raise ValueError(f"dynamics must be among {WORLDS.names()}, got {dyn!r}")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be an integer ≥ 1, got {steps!r}")
    start = time.perf_counter()
    out = check_output_dir(out_dir)
    equilibrium = paper_equilibrium()
    plan = [(scenario, dyn) for dyn in dynamics for scenario in scenarios]
    bar = ProgressBar(len(plan) * steps, "paper", enabled=progress, phases=3)
    done = 0

    def tick() -> None:
        nonlocal done
        done += 1
        bar.update(done)

    runs: dict[tuple[str, str], PaperRun] = {}
    for scenario, dyn in plan:
        runs[scenario.name, dyn] = run_scenario(scenario, dyn, steps, on_step=tick)
    bar.phase("checking")
    rows = [row for run in runs.values() for row in rows_of(run)]
    checks = evaluate_checks(runs, equilibrium)
    bar.phase(f"plotting into {out}")
    out.mkdir(parents=True, exist_ok=True)
    cleared = clear_owned(out, OWNED_FILES)
    figures = make_figures(runs, out, equilibrium)
    bar.phase("writing tables")
    table_md = out / "paper_table.md"
    table_md.write_text(table_markdown(rows, checks, equilibrium, steps), encoding="utf-8")
    table_csv = write_csv(rows, out / "paper_table.csv")
    bar.close()
    return PaperReport(
        rows, checks, figures, table_md, table_csv, equilibrium, runs, steps, time.perf_counter() - start,
        cleared,
    )


# --- command line --------------------------------------------------------------------------
#: the files the reproduction writes into its folder (globs): cleared before a rerun writes there
OWNED_FILES: tuple[str, ...] = (
    "paper_table.md", "paper_table.csv", "fig12_outside_*.png", "fig13_inside_*.png", "fig14_errors_*.png",
    "leader_stopped_V_*.png",
)


def _steps_option(text: str) -> int:

    return int_option(1)(text)


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of the reproduction: ``--out``, ``--steps``, ``--dynamics``, ``--quiet``."""
    parser.add_argument("--out", default="paper_results", help="output directory (default: paper_results)")
    parser.add_argument(
        "--steps", type=_steps_option, default=DEFAULT_STEPS,
        help=f"steps of {PAPER_DT} s per run (default {DEFAULT_STEPS} = {DEFAULT_STEPS * PAPER_DT:g} s)",
    )
    add_world_option(parser, EVERY_WORLD, every=True)
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def run_from_args(args: argparse.Namespace) -> int:
    """Run the reproduction for parsed ``args``, print the table, checks and files; exit code 0."""
    if args.steps < 1:
        print(f"reproduce-paper: error: --steps must be ≥ 1, got {args.steps}", file=sys.stderr)
        return 2
    dynamics = chosen_worlds(args.dynamics)
    try:
        report = run_paper(args.out, dynamics=dynamics, steps=args.steps, progress=not args.quiet)
    except ValueError as err:
        print(f"reproduce-paper: error: {err}", file=sys.stderr)
        return 2
    print(rows_markdown(report.rows, report.equilibrium, report.steps))
    print()
    print("checks (docs/navigation-function.md §10):")
    for check in report.checks:
        print("  " + check.line())
    print(summary_line(report.checks))
    if report.cleared:
        print(f"cleared {len(report.cleared)} file(s) of an earlier run from {args.out}")
    for path in [*report.figures, report.table_md, report.table_csv]:
        print(f"wrote {path}")
    print(f"{len(report.runs)} runs of {args.steps} steps in {report.elapsed:.1f} s")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python benchmarks/reproduce_paper.py [--out DIR] [--steps N] [--dynamics ...] [--quiet]``."""
    parser = argparse.ArgumentParser(
        prog="reproduce_paper", description="Run the paper's scenarios with the navigation-function controller."
    )
    add_arguments(parser)
    return run_from_args(parser.parse_args(argv))
