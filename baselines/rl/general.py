"""Formation-general training: one policy for every follower of every preset and of random formations.

The per-follower observation is formation-independent by design (parent slots), so one shared
policy can serve any formation. :class:`GeneralTask` is the training distribution: the presets
of :data:`formation_env.formation.PRESETS` and ``n_random`` random valid formations
(:func:`random_formation`), each a *member* with its own robot parameters (drawn inside
:data:`ROBOT_RANGES`, the ranges of the 3pi's estimated fields), pose and heading noise and
latency (:data:`NOISE_CHOICES`, :data:`LATENCY_CHOICES`), every member with the mixed leader
programs and starts of :mod:`baselines.rl.tasks` in the kinematic vector env. The members are
drawn from ``seed``, so a run's distribution is reproducible and recorded. A random formation in
which the navigation function itself collides in a few screening episodes is drawn again
(:func:`nf_collides`): there every episode risks a collision penalty the bounded correction cannot
avoid, and a seed whose formations did so trained nothing (its value loss was 10³–10⁴ times the
others').

:class:`ConcatVecEnv` puts the members' :class:`~baselines.rl.vec_env.VectorFollowerVecEnv` side
by side as one SB3 ``VecEnv``; :class:`ResidualVecEnv` turns one of them into the residual
policy's learning problem (:mod:`baselines.residual`): the learner sees the residual features and
chooses the correction ``a ∈ [−1, 1]²``, the env receives ``sat(u_NF + g δ_max a)``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from baselines.learned import FORMATION_GENERAL
from baselines.nf_policy import NavigationFunctionPolicy
from baselines.residual import DELTA_MAX, FEATURE_SIZE, GateOptions, ResidualCore
from baselines.rl.tasks import DEFAULT_COLLISION_PENALTY, LEADER_MIXES, mixed_leader, mixed_start
from baselines.rl.vec_env import NORMALISED_ACTIONS, VectorFollowerVecEnv
from formation_env import leader_follower_v0
from formation_env.formation import PRESETS, FollowerSpec, FormationSpec, preset
from formation_env.recipe import PerEnv, Recipe
from formation_env.robot import RobotParams
from formation_env.starts import check_random_start
from formation_env.validation import integer, number

#: the name a formation-general policy file records as its formation
GENERAL = FORMATION_GENERAL
#: RobotParams fields drawn per member: (low, high) around the 3pi's estimates (SI units)
ROBOT_RANGES: dict[str, tuple[float, float]] = {
    "wheel_base": (0.076, 0.084),
    "mass": (0.11, 0.15),
    "traction_force": (0.6, 1.0),
    "motor_lag": (0.03, 0.08),
    "dead_band": (0.005, 0.015),
}
#: (pose_noise m, heading_noise rad) choices per member
NOISE_CHOICES: tuple[tuple[float, float], ...] = ((0.0, 0.0), (0.002, 0.01), (0.005, 0.02))
#: latency choices per member (control steps)
LATENCY_CHOICES: tuple[int, ...] = (0, 1, 2)


def nf_collides(formation: FormationSpec, seed: int, episodes: int = 4, max_cycles: int = 600) -> bool:
    """Whether the navigation function collides in any of ``episodes`` kinematic episodes of
    ``formation`` from random starts (the leader stopped, then circling; env seeds ``seed + e``)."""
    for e in range(episodes):
        env = leader_follower_v0.parallel_env(formation=formation, init="random", dynamics="kinematic",
                                              leader="stop" if e % 2 == 0 else "circle", max_cycles=max_cycles)
        policy = NavigationFunctionPolicy.for_env(env)
        obs, infos = env.reset(seed=seed + e)
        while env.agents:
            obs, _, terms, _, infos = env.step(policy(obs))
            if any(terms.values()):
                return True
    return False


def random_formation(rng: np.random.Generator, robot: RobotParams | None = None, name: str = "random",
                     tries: int = 1000) -> FormationSpec:
    """A random valid formation the navigation function serves: 2–5 followers, each with one
    parent (any earlier robot) or two (two earlier robots), desired points within 2 m behind and
    1.2 m beside the leader and at least 0.35 m from each other; ``ValueError`` after ``tries``."""
    robot = robot or RobotParams()
    for _ in range(tries):
        n = int(rng.integers(2, 6))
        points = [(0.0, 0.0)]
        followers = []
        for k in range(1, n + 1):
            for _ in range(50):
                p = (float(rng.uniform(-2.0, 0.2)), float(rng.uniform(-1.2, 1.2)))
                if min(np.hypot(p[0] - q[0], p[1] - q[1]) for q in points) >= 0.35:
                    break
            points.append(p)
            if k == 1 or rng.random() < 0.5:
                parents = (int(rng.integers(0, k)),)
            else:
                parents = tuple(int(i) for i in np.sort(rng.choice(k, size=2, replace=False)))
            followers.append(FollowerSpec(parents, p))
        try:
            formation = FormationSpec(followers, name=name)
            formation.check_robot(robot)
            check_random_start(formation, robot, 8.0)
            NavigationFunctionPolicy(formation, robot)  # refuses what the law cannot serve
        except ValueError:
            continue
        return formation
    raise ValueError(f"no valid random formation in {tries} tries")


@dataclass(frozen=True)
class Member:
    """One part of the training distribution: a formation and the env settings of its envs."""

    formation: FormationSpec
    robot: dict[str, float]
    pose_noise: float
    heading_noise: float
    latency: int
    #: the leader mixture of its envs (:data:`baselines.rl.tasks.LEADER_MIXES`)
    leaders: str = "default"

    def recipe(self, max_cycles: int, collision_penalty: float, error_scale: float = 0.1,
               effort_weight: float = 0.01) -> Recipe:
        label = "mixed" if self.leaders == "default" else f"mixed_{self.leaders}"
        return Recipe(formation=self.formation, leader=PerEnv(lambda formation: mixed_leader(self.leaders), label),
                      init=PerEnv(mixed_start, "mixed"), world="kinematic", robot=RobotParams(**self.robot),
                      max_cycles=max_cycles, pose_noise=self.pose_noise, heading_noise=self.heading_noise,
                      latency=self.latency, collision_penalty=collision_penalty, error_scale=error_scale,
                      effort_weight=effort_weight)

    def to_dict(self) -> dict[str, Any]:
        return {
            "formation": self.formation.name,
            "followers": [{"parents": list(f.parents), "desired": list(f.desired)} for f in self.formation.followers],
            "robot": self.robot, "pose_noise": self.pose_noise, "heading_noise": self.heading_noise,
            "latency": self.latency, "leaders": self.leaders,
        }


@dataclass(frozen=True)
class GeneralTask:
    """The formation-general training distribution (module docstring); SI units."""

    seed: int = 0
    n_random: int = 3
    max_cycles: int = 600
    error_scale: float = 0.1
    effort_weight: float = 0.01
    collision_penalty: float = DEFAULT_COLLISION_PENALTY
    #: the first member of every preset is nominal (3pi defaults, no noise, no latency)
    nominal_presets: bool = True
    #: random formations in which the navigation function collides in one of this many screening
    #: episodes (:func:`nf_collides`) are drawn again: a formation whose every episode risks a
    #: collision penalty the correction cannot avoid gives PPO's value function returns it cannot fit
    screen_episodes: int = 4
    #: the leader programs of every member: a name of :data:`baselines.rl.tasks.LEADER_MIXES`
    leaders: str = "default"

    def __post_init__(self) -> None:
        if self.leaders not in LEADER_MIXES:
            raise ValueError(f"unknown leader mix {self.leaders!r}; choose one of {sorted(LEADER_MIXES)}")
        integer("seed", self.seed, minimum=0)
        integer("n_random (random formations)", self.n_random, minimum=0, maximum=100)
        integer("screen_episodes", self.screen_episodes, minimum=0, maximum=100)
        integer("max_cycles", self.max_cycles, minimum=1)
        number("collision_penalty", self.collision_penalty, minimum=0.0)

    def members(self) -> list[Member]:
        """The members, drawn from ``seed``: each preset, then the random formations."""
        key = dataclasses.astuple(self)
        if key not in _MEMBERS:
            _MEMBERS[key] = self._draw_members()
        return list(_MEMBERS[key])

    def _draw_members(self) -> list[Member]:
        rng = np.random.default_rng([self.seed, 17])
        formations = [preset(name) for name in PRESETS.names()]
        for i in range(self.n_random):
            for attempt in range(100):
                candidate = random_formation(rng, name=f"random_{i}")
                if not (self.screen_episodes and nf_collides(candidate, 1000 * i + attempt, self.screen_episodes)):
                    break
            else:
                raise ValueError(f"no random formation without NF collisions in 100 draws (seed {self.seed})")
            formations.append(candidate)
        out = []
        for i, formation in enumerate(formations):
            nominal = self.nominal_presets and i < len(PRESETS.names()) and i % 2 == 0
            robot = {} if nominal else {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in ROBOT_RANGES.items()}
            noise = NOISE_CHOICES[0] if nominal else NOISE_CHOICES[int(rng.integers(len(NOISE_CHOICES)))]
            latency = 0 if nominal else int(LATENCY_CHOICES[int(rng.integers(len(LATENCY_CHOICES)))])
            out.append(Member(formation, robot, noise[0], noise[1], latency, self.leaders))
        return out

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["formation"] = GENERAL
        d["members"] = [m.to_dict() for m in self.members()]
        d["robot_ranges"] = ROBOT_RANGES
        return d


#: members already drawn, by task (drawing screens formations with NF episodes)
_MEMBERS: dict[tuple, list[Member]] = {}


class ConcatVecEnv(VecEnv):
    """Several SB3 ``VecEnv`` of one observation and action space, side by side: sub-environment
    ``i`` of the whole is sub-environment ``i − offset_j`` of member ``j``."""

    def __init__(self, venvs: Sequence[VecEnv]) -> None:
        if not venvs:
            raise ValueError("ConcatVecEnv needs at least one VecEnv")
        first = venvs[0]
        for v in venvs[1:]:
            if v.observation_space != first.observation_space or v.action_space != first.action_space:
                raise ValueError("every VecEnv of a ConcatVecEnv must have the same spaces")
        self.venvs = list(venvs)
        self.sizes = [v.num_envs for v in self.venvs]
        self.offsets = np.cumsum([0, *self.sizes])
        super().__init__(int(self.offsets[-1]), first.observation_space, first.action_space)

    def _split(self, array: np.ndarray) -> list[np.ndarray]:
        return [array[a:b] for a, b in zip(self.offsets[:-1], self.offsets[1:])]

    def seed(self, seed: int | None = None) -> list[int | None]:
        out: list[int | None] = []
        for j, v in enumerate(self.venvs):
            out += list(v.seed(None if seed is None else seed + 10_000 * j))
        return out

    def reset(self) -> np.ndarray:
        return np.concatenate([v.reset() for v in self.venvs])

    def step_async(self, actions: np.ndarray) -> None:
        for v, a in zip(self.venvs, self._split(np.asarray(actions))):
            v.step_async(a)

    def step_wait(self):
        obs, rewards, dones, infos = [], [], [], []
        for v in self.venvs:
            o, r, d, i = v.step_wait()
            obs.append(o), rewards.append(r), dones.append(d), infos.extend(i)
        return np.concatenate(obs), np.concatenate(rewards), np.concatenate(dones), infos

    def close(self) -> None:
        for v in self.venvs:
            v.close()

    def _where(self, indices: None | int | Iterable[int]) -> list[tuple[int, int]]:
        if indices is None:
            indices = range(self.num_envs)
        elif isinstance(indices, (int, np.integer)):
            indices = [int(indices)]
        out = []
        for i in indices:
            j = int(np.searchsorted(self.offsets, i, side="right") - 1)
            out.append((j, int(i - self.offsets[j])))
        return out

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [self.venvs[j].get_attr(attr_name, k)[0] for j, k in self._where(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        for j, k in self._where(indices):
            self.venvs[j].set_attr(attr_name, value, k)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        return [self.venvs[j].env_method(method_name, *method_args, indices=k, **method_kwargs)[0]
                for j, k in self._where(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices=None) -> list[bool]:
        return [self.venvs[j].env_is_wrapped(wrapper_class, k)[0] for j, k in self._where(indices)]

    @property
    def n_copies(self) -> int:
        """Env copies in all members."""
        return int(sum(_base(v).n_copies for v in self.venvs))

    @property
    def agents(self) -> list[str]:
        """The members' formations and followers (``formation/follower``), in sub-environment order
        of each member's first copy."""
        return [f"{getattr(_base(v).env.spec.formation, 'name', '?')}/{a}" for v in self.venvs for a in _base(v).agents]

    @property
    def robot_action_space(self) -> spaces.Box:
        return _base(self.venvs[0]).robot_action_space

    @property
    def obs_size(self) -> int:
        return int(np.prod(self.observation_space.shape))

    @property
    def env_time(self) -> float:
        """Wall time (s) the members spent in their envs."""
        return float(sum(getattr(v, "env_time", 0.0) for v in self.venvs))

    def local_errors(self) -> np.ndarray:
        """Every sub-environment's local error (m) at the last step (before an automatic reset)."""
        return np.concatenate([_local_errors(v) for v in self.venvs])


def _base(venv: Any) -> VectorFollowerVecEnv:
    while not isinstance(venv, VectorFollowerVecEnv):
        venv = venv.venv
    return venv


def _local_errors(venv: Any) -> np.ndarray:
    infos = _base(venv).last_infos
    return np.asarray(infos.get("final_info", infos)["local_error"], dtype=np.float64).reshape(-1)



class ResidualVecEnv(VecEnvWrapper):
    """The residual policy's learning problem on one :class:`VectorFollowerVecEnv` (module
    docstring): observations are :func:`baselines.residual.features`, actions the correction."""

    def __init__(self, venv: VectorFollowerVecEnv, core: ResidualCore) -> None:
        if venv.history != 1:
            raise ValueError("the residual policy stacks no history: build the VectorFollowerVecEnv with history=1")
        if core.rows != venv.num_envs:
            raise ValueError(f"the core has {core.rows} rows for {venv.num_envs} sub-environments")
        space = spaces.Box(-np.inf, np.inf, (FEATURE_SIZE,), dtype=np.float32)
        super().__init__(venv, observation_space=space, action_space=NORMALISED_ACTIONS)
        self.core = core
        self._all = np.arange(venv.num_envs)
        self._seen: dict[str, np.ndarray] = {}
        self._actions = np.zeros((venv.num_envs, 2))

    @property
    def obs_size(self) -> int:
        return FEATURE_SIZE

    def local_errors(self) -> np.ndarray:
        """Every sub-environment's local error (m) at the last step (before an automatic reset)."""
        return _local_errors(self.venv)

    def reset(self) -> np.ndarray:
        raw = self.venv.reset()
        self.core.restart()
        self._seen = self.core.observe(self._all, raw.astype(np.float64))
        return self._seen["features"].astype(np.float32)

    def step_async(self, actions: np.ndarray) -> None:
        a = np.asarray(actions, dtype=np.float64).reshape(-1, 2)
        u = self.core.compose(self._seen["u_nf"], self._seen["gate"], a, self._seen["feedforward"])
        base = _base(self.venv)
        self.venv.step_async((u - base._centre) / base._half)

    def step_wait(self):
        raw, rewards, dones, infos = self.venv.step_wait()
        raw = raw.astype(np.float64)
        if not dones.any():
            self._seen = self.core.observe(self._all, raw)
            return self._seen["features"].astype(np.float32), rewards, dones, infos
        ended = np.flatnonzero(dones)
        last = raw.copy()
        last[ended] = np.array([infos[r]["terminal_observation"] for r in ended], dtype=np.float64)
        seen = self.core.observe(self._all, last)  # the ended rows' last step, with their old state
        for r in ended:
            infos[r]["terminal_observation"] = seen["features"][r].astype(np.float32)
        self.core.restart(ended)
        fresh = self.core.observe(ended, raw[ended])
        for key, value in fresh.items():
            seen[key][ended] = value
        self._seen = seen
        return seen["features"].astype(np.float32), rewards, dones, infos


def member_core(member: Member, venv: VectorFollowerVecEnv, delta_max: Sequence[float],
                gate: GateOptions | None = None) -> ResidualCore:
    """The residual core of ``venv``'s sub-environments (env × follower). It models the robot
    with the nominal 3pi parameters, as the deployed policy does: what it knows is the estimate,
    not the member's drawn robot; noise and latency are the member's (the env's settings)."""
    n_fol = member.formation.n_followers
    rows = [(member.formation, k) for _ in range(venv.n_copies) for k in range(1, n_fol + 1)]
    return ResidualCore(rows, RobotParams(), 0.05, latency=member.latency, pose_noise=member.pose_noise,
                        heading_noise=member.heading_noise, gate=gate, delta_max=delta_max)


def build_general_env(task: GeneralTask, n_envs: int, residual: bool, delta_max: Sequence[float] = DELTA_MAX,
                      gate: GateOptions | None = None) -> ConcatVecEnv:
    """The members of ``task`` as one ``VecEnv``: ``n_envs`` env copies in all (at least 4 per
    member), plain (the 16-entry observation, normalised actions) or residual."""
    members = task.members()
    per = max(4, int(n_envs) // len(members))
    venvs: list[VecEnv] = []
    for member in members:
        venv = VectorFollowerVecEnv(env_kwargs=member.recipe(task.max_cycles, task.collision_penalty, task.error_scale,
                                                                 task.effort_weight).env_kwargs(),
                                    n_envs=per)
        venvs.append(ResidualVecEnv(venv, member_core(member, venv, delta_max, gate)) if residual else venv)
    return ConcatVecEnv(venvs)


def residual_single_env(venv: VectorFollowerVecEnv, formation: FormationSpec, delta_max: Sequence[float],
                        gate: GateOptions | None = None, spec: Any = None) -> ResidualVecEnv:
    """A :class:`ResidualVecEnv` over one task's vector env (one formation, nominal robot)."""
    spec = spec or venv.env.spec
    rows = [(formation, k) for _ in range(venv.n_copies) for k in range(1, formation.n_followers + 1)]
    core = ResidualCore(rows, spec.robot, spec.dt, latency=spec.latency, pose_noise=spec.pose_noise,
                        heading_noise=spec.heading_noise, gate=gate, delta_max=delta_max)
    return ResidualVecEnv(venv, core)
