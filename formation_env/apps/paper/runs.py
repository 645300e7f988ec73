"""The paper's runs: its constants (SI units), scenarios as recipes, and one recorded run."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from baselines import NavigationFunctionPolicy
from formation_env.apps.plotting import EpisodeRecord, EpisodeRecorder
from formation_env.leaders import LeaderChoice
from formation_env.recipe import Recipe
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
    recorder = EpisodeRecorder.for_env(env)
    min_distance: list[list[float]] = []
    v_active: list[list[float]] = []
    v_functions: list[dict[str, list[float]]] = [{} for _ in agents]
    active: list[list[str]] = [[] for _ in agents]
    switches: list[list[int]] = []

    def sample(infos: dict) -> None:
        recorder.sample(env, infos)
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
