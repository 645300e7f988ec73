"""Training tasks: a distribution of episodes, not one trajectory.

A :class:`Task` names the formation, the leader program, the start, the
dynamics, the robot, the episode length and the reward weights of
``leader_follower_v0``; :meth:`Task.make_env` builds one env of it. With
``leader="mixed"`` the leader runs a :class:`MixedLeader`, which picks one of
several programs at every env reset; with ``init="mixed"`` the start is a
:class:`MixedStart`, which picks one of several starts at every env reset.
Both draw from the generators the env hands them on reset (derived from the
env's own seeded stream), so a seeded env replays the same sequence of
episodes.

:data:`DEFAULT_TASK`: the ``triangle`` formation, :data:`DEFAULT_LEADERS`
(stop, straight lines and circles at a few speeds and radii, both turning
directions, figure eight, stop-and-go, smooth random input), the starts of
:data:`DEFAULT_STARTS` (in formation, random, the paper's outside and inside
starts), kinematic dynamics (see :data:`DEFAULT_DYNAMICS`), the 3pi robot, 600
steps of 0.05 s (30 s), the env's reward with a collision penalty of 300
instead of 10 (see :data:`DEFAULT_COLLISION_PENALTY`; error scale 0.1 m and
effort weight 0.01 as in the env). :func:`evaluate` runs a policy over episodes of a task and
summarises its local error and collisions. Speeds in m/s, turn rates in
rad/s, lengths in metres, times in seconds.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from formation_env.formation import PRESETS, FormationSpec, preset
from formation_env.leaders import LEADERS, LeaderChoice, MixedLeader, probabilities
from formation_env.recipe import PerEnv, Recipe
from formation_env.robot import RobotParams
from formation_env.starts import INITS, check_init_name, make_start

__all__ = ["DEFAULT_LEADERS", "DEFAULT_STARTS", "DEFAULT_TASK", "MixedLeader", "MixedStart", "Task", "evaluate",
           "mixed_leader", "mixed_start", "FAST_LEADERS", "LEADER_MIXES"]


class MixedStart:
    """An ``init`` callable of the env: at every reset picks one of the start names ``inits``
    (``formation_env.starts.INITS``) with probabilities ``weights`` and builds it with the
    generator the env passes."""

    def __init__(self, inits: Sequence[str], weights: Sequence[float] | None = None) -> None:
        inits = list(inits)
        if not inits or any(i not in INITS for i in inits):
            raise ValueError(f"inits must be a non-empty list of names from {INITS.names()}, got {inits!r}")
        self.inits = inits
        self.weights = probabilities(weights, len(inits), "weights")
        self.last: str | None = None

    def __call__(self, rng: np.random.Generator, formation: FormationSpec, robot: RobotParams):
        self.last = self.inits[int(rng.choice(len(self.inits), p=self.weights))]
        return make_start(self.last, rng, formation, robot)

    def __repr__(self) -> str:
        return f"MixedStart({self.inits})"


#: the leader programs of the default task: configurations of :data:`~formation_env.leaders.LEADERS`
#: (the label names the member in a task's description) and their weights
DEFAULT_LEADERS: tuple[tuple[LeaderChoice, float], ...] = (
    (LeaderChoice("stop", {}, "stop"), 2.0),
    (LeaderChoice("straight", {"v": 0.05}, "straight 0.05 m/s"), 1.0),
    (LeaderChoice("straight", {"v": 0.1}, "straight 0.1 m/s"), 1.0),
    (LeaderChoice("straight", {"v": 0.15}, "straight 0.15 m/s"), 1.0),
    (LeaderChoice("circle", {"v": 0.1, "radius": 1.0}, "circle 0.1 m/s, r 1 m (left)"), 1.0),
    (LeaderChoice("circle", {"v": 0.05, "radius": 0.5}, "circle 0.05 m/s, r 0.5 m (left)"), 1.0),
    (LeaderChoice("circle", {"v": 0.15, "radius": 1.5}, "circle 0.15 m/s, r 1.5 m (left)"), 1.0),
    (LeaderChoice("arc", {"v": 0.1, "omega": -0.1}, "arc 0.1 m/s, r 1 m (right)"), 1.0),
    (LeaderChoice("arc", {"v": 0.1, "omega": -1.0 / 6.0}, "arc 0.1 m/s, r 0.6 m (right)"), 1.0),
    (LeaderChoice("figure8", {"v": 0.1, "radius": 0.75}, "figure8 0.1 m/s, r 0.75 m"), 1.0),
    (LeaderChoice("stop_and_go", {"v": 0.1, "radius": 1.0, "go": 8.0, "stop": 4.0},
                  "stop_and_go 0.1 m/s, r 1 m, 8 s / 4 s"), 1.0),
    (LeaderChoice("random", {}, "random (v 0.1 ± 0.06 m/s, |ω| ≤ 0.4 rad/s)"), 2.0),
)

#: the starts of the default task: name → weight (paper starts only where the formation allows)
DEFAULT_STARTS: dict[str, float] = {"formation": 1.0, "random": 3.0, "paper_outside": 0.5, "paper_inside": 0.5}


#: leader programs a formation-general run may add to :data:`DEFAULT_LEADERS` (``--leader-mix fast``):
#: faster circles, arcs and lines (up to 0.25 m/s) and stop-and-go of other speeds and periods,
#: so that the learner sees the leader faster than 0.15 m/s and stopping at other rhythms
FAST_LEADERS: tuple[tuple[LeaderChoice, float], ...] = (
    (LeaderChoice("straight", {"v": 0.22}, "straight 0.22 m/s"), 1.0),
    (LeaderChoice("circle", {"v": 0.2, "radius": 1.5}, "circle 0.2 m/s, r 1.5 m (left)"), 1.0),
    (LeaderChoice("circle", {"v": 0.25, "radius": 2.0}, "circle 0.25 m/s, r 2 m (left)"), 1.0),
    (LeaderChoice("arc", {"v": 0.2, "omega": -0.25}, "arc 0.2 m/s, r 0.8 m (right)"), 1.0),
    (LeaderChoice("stop_and_go", {"v": 0.15, "radius": 1.5, "go": 6.0, "stop": 3.0},
                  "stop_and_go 0.15 m/s, r 1.5 m, 6 s / 3 s"), 1.0),
    (LeaderChoice("stop_and_go", {"v": 0.08, "radius": 0.75, "go": 5.0, "stop": 5.0},
                  "stop_and_go 0.08 m/s, r 0.75 m, 5 s / 5 s"), 1.0),
)
#: the leader mixtures by the name ``--leader-mix`` takes
LEADER_MIXES: dict[str, tuple[tuple[LeaderChoice, float], ...]] = {
    "default": DEFAULT_LEADERS,
    "fast": DEFAULT_LEADERS + FAST_LEADERS,
}


def mixed_leader(mix: str = "default") -> MixedLeader:
    """A fresh :class:`MixedLeader` of the mixture ``mix`` of :data:`LEADER_MIXES` (default:
    :data:`DEFAULT_LEADERS`); ``ValueError`` naming the known mixtures for another name."""
    if mix not in LEADER_MIXES:
        raise ValueError(f"unknown leader mix {mix!r}; choose one of {sorted(LEADER_MIXES)}")
    choices = LEADER_MIXES[mix]
    return MixedLeader([choice.build() for choice, _ in choices], [w for _, w in choices])


def mixed_start(formation: FormationSpec) -> MixedStart:
    """A :class:`MixedStart` of :data:`DEFAULT_STARTS` that ``formation`` supports."""
    names, weights = [], []
    for name, weight in DEFAULT_STARTS.items():
        try:
            check_init_name(name, formation)
        except ValueError:
            continue
        names.append(name)
        weights.append(weight)
    return MixedStart(names, weights)


#: The world of the default task. A training episode ends at the first contact between robots
#: (the env's ``terminate_on_collision``), and until then pymunk moves every robot along the same
#: unicycle arcs as the kinematic world, one 10 ms physics substep later; its contact physics would
#: only ever act in an episode's last step. The kinematic world runs the same drive model (lag, dead
#: band, saturation) at a fraction of the cost, which keeps the env's share of PPO's wall time low
#: (``benchmarks/train_throughput.py``). Policies are evaluated in pymunk
#: (:data:`EVALUATION_DYNAMICS`, ``formation-env compare``), where they will be used.
DEFAULT_DYNAMICS = "kinematic"
#: the world learned policies are evaluated in after training
EVALUATION_DYNAMICS = "pymunk"


@dataclass(frozen=True)
class Task:
    """A training task (SI units). ``leader`` and ``init`` are env names or ``"mixed"``;
    ``error_scale`` (m), ``effort_weight``, ``collision_penalty`` are the env's reward weights;
    ``robot`` holds :class:`~formation_env.RobotParams` fields that differ from the defaults."""

    formation: str = "triangle"
    leader: str = "mixed"
    init: str = "mixed"
    dynamics: str = DEFAULT_DYNAMICS
    max_cycles: int = 600
    dt: float = 0.05
    physics_substeps: int = 5
    error_scale: float = 0.1
    effort_weight: float = 0.01
    collision_penalty: float = 10.0
    robot: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.leader != "mixed" and self.leader not in LEADERS:
            raise ValueError(f"leader must be 'mixed' or one of {sorted(LEADERS)}, got {self.leader!r}")
        if self.leader == "external":
            raise ValueError("leader='external' needs someone to drive it; it cannot be trained on")
        if self.init != "mixed" and self.init not in INITS:
            raise ValueError(f"init must be 'mixed' or one of {INITS.names()}, got {self.init!r}")
        if self.formation not in PRESETS:
            raise ValueError(f"formation must be one of {PRESETS.names()}, got {self.formation!r}")

    def robot_params(self) -> RobotParams:
        return RobotParams(**self.robot)

    def recipe(self) -> Recipe:
        """The :class:`~formation_env.recipe.Recipe` of one env of this task (the mixtures are
        built fresh for every env)."""
        leader = PerEnv(lambda formation: mixed_leader(), "mixed") if self.leader == "mixed" else self.leader
        init = PerEnv(mixed_start, "mixed") if self.init == "mixed" else self.init
        return Recipe(formation=preset(self.formation), leader=leader, init=init, world=self.dynamics,
                      robot=self.robot_params(), max_cycles=self.max_cycles, dt=self.dt,
                      physics_substeps=self.physics_substeps, error_scale=self.error_scale,
                      effort_weight=self.effort_weight, collision_penalty=self.collision_penalty)

    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``leader_follower_v0.parallel_env`` (fresh programs every call)."""
        return self.recipe().env_kwargs()

    def make_env(self, **overrides: Any):
        """One ``leader_follower_v0`` parallel env of this task; ``overrides`` go to the env."""
        return self.recipe().make_env(**overrides)

    def __call__(self):
        """The task is its own env factory (for :class:`baselines.rl.vec_env.FollowerVecEnv`)."""
        return self.make_env()

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able description, with the members of the mixtures spelled out."""
        d = dataclasses.asdict(self)
        if self.leader == "mixed":
            d["leader_programs"] = [{"program": choice.label, "weight": w} for choice, w in DEFAULT_LEADERS]
        if self.init == "mixed":
            start = mixed_start(preset(self.formation))
            d["inits"] = [{"init": n, "weight": float(w)} for n, w in zip(start.inits, start.weights)]
        return d

    def replace(self, **changes: Any) -> "Task":
        return dataclasses.replace(self, **changes)


#: the collision penalty of the default task: the env's default (10) is less than what a follower far
#: from its goal expects to pay for the error over the next seconds, so ending the episode in a crash
#: would pay off; 300 is well above what recovering from the farthest default start costs (about 100
#: for a decent policy, less once discounted)
DEFAULT_COLLISION_PENALTY = 300.0

#: the default training task (see the module docstring)
DEFAULT_TASK = Task(collision_penalty=DEFAULT_COLLISION_PENALTY)


@dataclass
class Evaluation:
    """Summary of a policy over episodes of a task (SI units)."""

    episodes: int
    mean_local_error: float  #: m, over every follower and step
    final_local_error: float  #: m, mean over episodes of the largest error at the last step
    collisions: int  #: episodes that ended in contact
    mean_return: float  #: per follower and episode
    per_episode: list[dict[str, Any]]

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def evaluate(policy: Any, task: Task, episodes: int = 10, seed: int = 10_000, env: Any = None) -> Evaluation:
    """Run ``policy`` (``policy(obs, infos) -> actions`` in SI units, with ``reset(seed)``) for
    ``episodes`` episodes of ``task``, episode ``e`` from ``env.reset(seed=seed + e)``."""
    env = task.make_env() if env is None else env
    base = env.unwrapped
    rows = []
    for e in range(episodes):
        if hasattr(policy, "reset"):
            policy.reset(seed + e)
        obs, infos = env.reset(seed=seed + e)
        leader = getattr(base.leader, "active", base.leader)
        start = getattr(base.init, "last", base.init)
        errors, ret, collided, steps = [], 0.0, False, 0
        last = [infos[a]["local_error"] for a in env.possible_agents]
        while env.agents:
            obs, rewards, terms, truncs, infos = env.step(policy(obs, infos))
            steps += 1
            last = [infos[a]["local_error"] for a in env.possible_agents]
            errors.append(last)
            ret += sum(rewards.values()) / len(rewards)
            collided |= any(infos[a]["collision"] for a in env.possible_agents)
        rows.append({
            "seed": seed + e,
            "leader": repr(leader),
            "init": start if isinstance(start, str) else repr(start),
            "steps": steps,
            "mean_local_error": float(np.mean(errors)),
            "final_local_error": float(max(last)),
            "collision": bool(collided),
            "return": float(ret),
        })
    return Evaluation(
        episodes=episodes,
        mean_local_error=float(np.mean([r["mean_local_error"] for r in rows])),
        final_local_error=float(np.mean([r["final_local_error"] for r in rows])),
        collisions=int(sum(r["collision"] for r in rows)),
        mean_return=float(np.mean([r["return"] for r in rows])),
        per_episode=rows,
    )
